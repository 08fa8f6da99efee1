//! Python objects to the values the Rust crates take, and JSON values back to plain Python
//! objects (`dict`, `list`, `float`, …: what `json.loads` of the CLI's `--json` output gives).
//!
//! Every fault here is a `ValueError` whose message names the argument, so that a caller never
//! sees a bare `TypeError` from deep inside PyO3.

use llmctrl_tasks::input::ControlItem;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyBytes, PyDict, PyFloat, PyList, PyString};
use serde_json::Value;

/// A `ValueError` with `msg`.
pub fn value_error(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// The Python type name of `obj`, for messages.
fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "object".into())
}

/// `str(obj)`, for messages.
fn text_of(obj: &Bound<'_, PyAny>) -> String {
    obj.str()
        .map(|s| s.to_string())
        .unwrap_or_else(|_| type_name(obj))
}

/// A JSON value as the plain Python object `json.loads` would give for its text.
pub fn to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                i.into_pyobject(py)?.into_any()
            } else if let Some(u) = n.as_u64() {
                u.into_pyobject(py)?.into_any()
            } else {
                PyFloat::new(py, n.as_f64().unwrap_or(f64::NAN)).into_any()
            }
        }
        Value::String(s) => PyString::new(py, s).into_any(),
        Value::Array(items) => {
            let list = PyList::empty(py);
            for x in items {
                list.append(to_py(py, x)?)?;
            }
            list.into_any()
        }
        Value::Object(map) => {
            let dict = PyDict::new(py);
            for (k, x) in map {
                dict.set_item(k, to_py(py, x)?)?;
            }
            dict.into_any()
        }
    })
}

/// A plain Python object (what `json.loads` gives: dicts with string keys, lists, tuples,
/// numbers, strings, `None`) as a JSON value; `what` names it in a fault.
pub fn from_py(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Value> {
    if obj.is_none() {
        return Ok(Value::Null);
    }
    if let Ok(b) = obj.cast::<PyBool>() {
        return Ok(Value::Bool(b.is_true()));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(Value::String(s.to_string()));
    }
    if let Ok(i) = obj.extract::<i64>() {
        if !obj.is_instance_of::<PyFloat>() {
            return Ok(Value::from(i));
        }
    }
    if obj.is_instance_of::<PyFloat>() {
        let x: f64 = obj.extract()?;
        // JSON has no NaN or infinity; the CLI writes them as null too.
        return Ok(serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number));
    }
    if let Ok(d) = obj.cast::<PyDict>() {
        let mut map = serde_json::Map::new();
        for (k, v) in d.iter() {
            let key = k.cast::<PyString>().map_err(|_| {
                value_error(format!("{what}: a key {} is not a string", text_of(&k)))
            })?;
            let key = key.to_string();
            let value = from_py(&v, &format!("{what}[{key:?}]"))?;
            map.insert(key, value);
        }
        return Ok(Value::Object(map));
    }
    if is_sequence(obj) {
        let mut out = Vec::new();
        for (i, item) in obj.try_iter()?.enumerate() {
            out.push(from_py(&item?, &format!("{what}[{i}]"))?);
        }
        return Ok(Value::Array(out));
    }
    Err(value_error(format!(
        "{what}: a {} cannot be read as JSON data",
        type_name(obj)
    )))
}

/// A list, tuple or other iterable that is not text, bytes or a mapping.
fn is_sequence(obj: &Bound<'_, PyAny>) -> bool {
    !obj.is_instance_of::<PyString>()
        && !obj.is_instance_of::<PyBytes>()
        && !obj.is_instance_of::<PyDict>()
        && obj.try_iter().is_ok()
}

/// A number the way the decoder would read it: a float, an int or anything with `__float__`
/// (NumPy scalars); never a bool or a string.
fn number(obj: &Bound<'_, PyAny>) -> Option<f64> {
    if obj.is_instance_of::<PyBool>() || obj.is_instance_of::<PyString>() {
        return None;
    }
    obj.extract::<f64>().ok()
}

/// A state as given: the CLI's text (`"0.5,-0.3"`) or a sequence of numbers.
pub use llmctrl_eval::rewards::StateSpec as StateArg;

/// Reads a state argument; a component that is not a number is the CLI's
/// `--state: 'x' is not a number`.
pub fn state_arg(obj: &Bound<'_, PyAny>) -> PyResult<StateArg> {
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(StateArg::Text(s.to_string()));
    }
    if !is_sequence(obj) {
        return Err(value_error(format!(
            "--state: expected a list of numbers or a text such as '0.5,-0.3', got a {}",
            type_name(obj)
        )));
    }
    let mut values = Vec::new();
    for item in obj.try_iter()? {
        let item = item?;
        match number(&item) {
            Some(x) => values.push(x),
            None => {
                return Err(value_error(
                    llmctrl_tasks::input::not_a_number(&text_of(&item)).0,
                ))
            }
        }
    }
    Ok(StateArg::Values(values))
}

/// A control sequence as given: the CLI's JSON text, or a list of numbers or of vectors.
pub enum ControlsArg {
    Json(String),
    Items(Vec<ControlItem>),
}

/// Reads a controls argument (checked against the system later, by
/// `llmctrl_tasks::input::controls_from_items`).
pub fn controls_arg(obj: &Bound<'_, PyAny>) -> PyResult<ControlsArg> {
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(ControlsArg::Json(s.to_string()));
    }
    if !is_sequence(obj) {
        return Err(value_error(format!(
            "controls: expected a list of controls, got a {}",
            type_name(obj)
        )));
    }
    let mut items = Vec::new();
    for item in obj.try_iter()? {
        let item = item?;
        items.push(if is_sequence(&item) {
            let mut row = Vec::new();
            for x in item.try_iter()? {
                row.push(number(&x?));
            }
            ControlItem::Row(row)
        } else {
            ControlItem::Scalar(number(&item))
        });
    }
    Ok(ControlsArg::Items(items))
}

/// A list of strings (`completions`); `what` names it in a fault.
pub fn str_list(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<String>> {
    if !is_sequence(obj) {
        return Err(value_error(format!(
            "{what}: expected a list of strings, got a {}",
            type_name(obj)
        )));
    }
    let mut out = Vec::new();
    for (i, item) in obj.try_iter()?.enumerate() {
        let item = item?;
        match item.cast::<PyString>() {
            Ok(s) => out.push(s.to_string()),
            Err(_) => {
                return Err(value_error(format!(
                    "{what}[{i}]: expected a string, got a {}",
                    type_name(&item)
                )))
            }
        }
    }
    Ok(out)
}

/// The items of a list argument, each kept as a Python object for a second look.
pub fn items<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Vec<Bound<'py, PyAny>>> {
    if !is_sequence(obj) {
        return Err(value_error(format!(
            "{what}: expected a list, got a {}",
            type_name(obj)
        )));
    }
    obj.try_iter()?.collect()
}

/// A built-in system name or a system file's path (`str` or `os.PathLike`).
pub fn system_arg(obj: &Bound<'_, PyAny>) -> PyResult<String> {
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(s.to_string());
    }
    if let Ok(path) = obj.call_method0("__fspath__") {
        if let Ok(s) = path.cast::<PyString>() {
            return Ok(s.to_string());
        }
    }
    Err(value_error(format!(
        "system: expected a built-in system name or the path of a system file, got a {}",
        type_name(obj)
    )))
}

/// A whole number (`flag` names it in a fault, as the CLI's flag).
pub fn int_arg(obj: &Bound<'_, PyAny>, flag: &str) -> PyResult<i128> {
    if obj.is_instance_of::<PyBool>() || obj.is_instance_of::<PyFloat>() {
        return Err(value_error(format!(
            "{flag}: expected a whole number, got {}",
            text_of(obj)
        )));
    }
    obj.extract::<i128>().map_err(|_| {
        value_error(format!(
            "{flag}: expected a whole number, got {}",
            text_of(obj)
        ))
    })
}

/// A real number (`flag` names it in a fault).
pub fn float_arg(obj: &Bound<'_, PyAny>, flag: &str) -> PyResult<f64> {
    number(obj)
        .ok_or_else(|| value_error(format!("{flag}: expected a number, got {}", text_of(obj))))
}
