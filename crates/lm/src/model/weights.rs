//! Weights I/O in the Hugging Face layout: a directory with `config.json`, one or sharded
//! `*.safetensors` (with `model.safetensors.index.json`) and `tokenizer.json`.

use crate::error::{LmError, Result};
use crate::model::config::Config;
use crate::model::Model;
use crate::tokenizer::Tokenizer;
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Read every tensor of the checkpoint in `dir`: the shards named by
/// `model.safetensors.index.json` if present, else every `*.safetensors` file.
pub fn load_safetensors_dir(dir: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let index = dir.join("model.safetensors.index.json");
    let files: Vec<PathBuf> = if index.exists() {
        let text = std::fs::read_to_string(&index).map_err(|e| LmError::io(&index, e))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|source| LmError::Json {
            path: index.clone(),
            source,
        })?;
        let map = v
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| LmError::Safetensors {
                path: index.clone(),
                msg: "no `weight_map` object".into(),
            })?;
        let mut shards: Vec<String> = map
            .values()
            .filter_map(|s| s.as_str().map(str::to_string))
            .collect();
        shards.sort();
        shards.dedup();
        shards.into_iter().map(|s| dir.join(s)).collect()
    } else {
        let mut f: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| LmError::io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|x| x == "safetensors")
                    && p.file_name().is_some_and(|n| n != "expected.safetensors")
            })
            .collect();
        f.sort();
        f
    };
    if files.is_empty() {
        return Err(LmError::Safetensors {
            path: dir.to_path_buf(),
            msg: "no *.safetensors weights in this directory".into(),
        });
    }
    let mut all = HashMap::new();
    for f in files {
        let t = candle_core::safetensors::load(&f, device).map_err(|e| LmError::Safetensors {
            path: f.clone(),
            msg: e.to_string(),
        })?;
        all.extend(t);
    }
    Ok(all)
}

/// Load `config.json` and the weights of a HF directory.
pub fn load_hf_model(dir: &Path, device: &Device) -> Result<Model> {
    let cfg = Config::from_file(&dir.join("config.json"))?;
    let tensors = load_safetensors_dir(dir, device)?;
    Model::from_tensors(cfg, tensors, device)
}

/// Load a HF directory's model and its `tokenizer.json`.
pub fn load_hf(dir: &Path, device: &Device) -> Result<(Model, Tokenizer)> {
    let model = load_hf_model(dir, device)?;
    let tok = Tokenizer::from_hf_dir(dir, &model.cfg.eos_ids())?;
    Ok((model, tok))
}

/// Save tensors into one safetensors file.
pub fn save_safetensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    candle_core::safetensors::save(tensors, path).map_err(|e| LmError::Safetensors {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })
}

impl Model {
    /// Write `config.json` and `model.safetensors` (HF layout; a tied head is not duplicated).
    pub fn save_hf(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| LmError::io(dir, e))?;
        let p = dir.join("config.json");
        std::fs::write(&p, self.cfg.to_json()).map_err(|e| LmError::io(&p, e))?;
        save_safetensors(&self.state_dict(), &dir.join("model.safetensors"))
    }
}

/// Load a model named by path: a `.gguf` file or a HF directory.
pub fn load_path(path: &Path, device: &Device) -> Result<(Model, Tokenizer)> {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("gguf"))
    {
        crate::model::gguf::load_gguf(path, device)
    } else if path.is_dir() {
        load_hf(path, device)
    } else {
        Err(LmError::Config(format!(
            "{}: expected a HF model directory (config.json, *.safetensors, tokenizer.json) or a .gguf file",
            path.display()
        )))
    }
}
