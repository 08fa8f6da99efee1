//! The compiled form: a flat list of register instructions over f64, run as plain numbers for
//! the integrator and as dual numbers for the Jacobians.
//!
//! Register file: `[t | s_0 … s_{n−1} | a_0 … a_{m−1} | constants | temporaries]`. Constant
//! sub-expressions are folded at compile time; temporaries are allocated by tree depth, so a
//! program needs only as many as its deepest expression.

use std::ops::Range;

use super::parse::{parse, BinOp, Node, NodeKind};
use super::{Binding, ExprError, ExprErrorKind, Func, Scope};

/// Register files up to this size live on the stack; larger programs allocate.
const INLINE_REGS: usize = 48;

/// One instruction: `dst = f(a[, b])`, or `Store(out, src)`: output `out` = register `src`.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Op {
    Add(u16, u16, u16),
    Sub(u16, u16, u16),
    Mul(u16, u16, u16),
    Div(u16, u16, u16),
    /// x^y with both operands varying.
    Pow(u16, u16, u16),
    /// x^k with k a constant register that is not an integer.
    PowK(u16, u16, u16),
    /// x^n with an integer constant n.
    Powi(u16, u16, i32),
    Atan2(u16, u16, u16),
    Min(u16, u16, u16),
    Max(u16, u16, u16),
    Neg(u16, u16),
    Sin(u16, u16),
    Cos(u16, u16),
    Tan(u16, u16),
    Exp(u16, u16),
    Log(u16, u16),
    Sqrt(u16, u16),
    Abs(u16, u16),
    Tanh(u16, u16),
    Store(u16, u16),
}

/// A register before layout: constants and temporaries get their indices once all are known.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Reg {
    Input(u16),
    Const(u16),
    Temp(u16),
}

/// A compiled sub-expression: a number known at compile time, or a register.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Operand {
    Const(f64),
    Reg(Reg),
}

/// Where an instruction came from: expression index and byte range of its text.
#[derive(Debug, Clone, PartialEq)]
struct Origin {
    expr: usize,
    span: Range<usize>,
}

/// The first instruction that turns finite inputs into a non-finite value.
#[derive(Debug, Clone, PartialEq)]
pub struct NonFinite {
    /// Index of the expression.
    pub expr: usize,
    /// Byte range of the offending sub-expression in that expression's text.
    pub span: Range<usize>,
    /// What went wrong, e.g. `divides by zero`.
    pub what: String,
}

/// Expressions compiled into one register program.
#[derive(Debug, Clone, PartialEq)]
pub struct Program {
    ops: Vec<Op>,
    origins: Vec<Origin>,
    consts: Vec<f64>,
    state_dim: usize,
    control_dim: usize,
    outputs: usize,
    /// First constant register; temporaries follow the constants.
    const_base: usize,
    regs: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BinKind {
    Add,
    Sub,
    Mul,
    Div,
    Pow,
    PowK,
    Atan2,
    Min,
    Max,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum UnKind {
    Neg,
    Sin,
    Cos,
    Tan,
    Exp,
    Log,
    Sqrt,
    Abs,
    Tanh,
}

/// An instruction before register layout.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Ir {
    Bin(BinKind, Reg, Reg, Reg),
    Un(UnKind, Reg, Reg),
    Powi(Reg, Reg, i32),
    Store(usize, Reg),
}

fn bin_value(k: BinKind, x: f64, y: f64) -> f64 {
    match k {
        BinKind::Add => x + y,
        BinKind::Sub => x - y,
        BinKind::Mul => x * y,
        BinKind::Div => x / y,
        BinKind::Pow | BinKind::PowK => x.powf(y),
        BinKind::Atan2 => x.atan2(y),
        BinKind::Min => x.min(y),
        BinKind::Max => x.max(y),
    }
}

fn un_value(k: UnKind, x: f64) -> f64 {
    match k {
        UnKind::Neg => -x,
        UnKind::Sin => x.sin(),
        UnKind::Cos => x.cos(),
        UnKind::Tan => x.tan(),
        UnKind::Exp => x.exp(),
        UnKind::Log => x.ln(),
        UnKind::Sqrt => x.sqrt(),
        UnKind::Abs => x.abs(),
        UnKind::Tanh => x.tanh(),
    }
}

/// x^n for an integer n: the same multiplications as `x * x` for n = 2, so that a file's
/// `x^2` reproduces code that writes `x * x` bit for bit.
fn powi_value(x: f64, n: i32) -> f64 {
    match n {
        2 => x * x,
        _ => x.powi(n),
    }
}

/// Runs one instruction on the register file `r`; `Store` writes `out`.
#[inline(always)]
fn exec(op: Op, r: &mut [f64], out: &mut [f64]) {
    match op {
        Op::Add(d, x, y) => r[d as usize] = r[x as usize] + r[y as usize],
        Op::Sub(d, x, y) => r[d as usize] = r[x as usize] - r[y as usize],
        Op::Mul(d, x, y) => r[d as usize] = r[x as usize] * r[y as usize],
        Op::Div(d, x, y) => r[d as usize] = r[x as usize] / r[y as usize],
        Op::Pow(d, x, y) | Op::PowK(d, x, y) => r[d as usize] = r[x as usize].powf(r[y as usize]),
        Op::Powi(d, x, n) => r[d as usize] = powi_value(r[x as usize], n),
        Op::Atan2(d, x, y) => r[d as usize] = r[x as usize].atan2(r[y as usize]),
        Op::Min(d, x, y) => r[d as usize] = r[x as usize].min(r[y as usize]),
        Op::Max(d, x, y) => r[d as usize] = r[x as usize].max(r[y as usize]),
        Op::Neg(d, x) => r[d as usize] = -r[x as usize],
        Op::Sin(d, x) => r[d as usize] = r[x as usize].sin(),
        Op::Cos(d, x) => r[d as usize] = r[x as usize].cos(),
        Op::Tan(d, x) => r[d as usize] = r[x as usize].tan(),
        Op::Exp(d, x) => r[d as usize] = r[x as usize].exp(),
        Op::Log(d, x) => r[d as usize] = r[x as usize].ln(),
        Op::Sqrt(d, x) => r[d as usize] = r[x as usize].sqrt(),
        Op::Abs(d, x) => r[d as usize] = r[x as usize].abs(),
        Op::Tanh(d, x) => r[d as usize] = r[x as usize].tanh(),
        Op::Store(o, x) => out[o as usize] = r[x as usize],
    }
}

struct Compiler {
    ir: Vec<Ir>,
    origins: Vec<Origin>,
    consts: Vec<f64>,
    temps: usize,
    state_dim: usize,
    expr: usize,
}

impl Compiler {
    fn push(&mut self, ir: Ir, span: &Range<usize>) {
        self.ir.push(ir);
        self.origins.push(Origin {
            expr: self.expr,
            span: span.clone(),
        });
    }

    /// The register holding `x`: constants are shared by bit pattern.
    fn constant(&mut self, x: f64) -> Reg {
        let i = match self.consts.iter().position(|c| c.to_bits() == x.to_bits()) {
            Some(i) => i,
            None => {
                self.consts.push(x);
                self.consts.len() - 1
            }
        };
        Reg::Const(i as u16)
    }

    fn register(&mut self, x: Operand) -> Reg {
        match x {
            Operand::Reg(r) => r,
            Operand::Const(c) => self.constant(c),
        }
    }

    fn temp(&mut self, depth: usize) -> Reg {
        self.temps = self.temps.max(depth + 1);
        Reg::Temp(depth as u16)
    }

    /// Compiles `node` so that it uses temporaries `depth..` only; folds constant subtrees
    /// whose value is finite (a non-finite one stays an instruction, so that the check at the
    /// target can point at it).
    fn compile(&mut self, node: &Node, depth: usize) -> Operand {
        match &node.kind {
            NodeKind::Num(x) => Operand::Const(*x),
            NodeKind::Var(b) => match *b {
                Binding::Time => Operand::Reg(Reg::Input(0)),
                Binding::State(i) => Operand::Reg(Reg::Input((1 + i) as u16)),
                Binding::Control(i) => Operand::Reg(Reg::Input((1 + self.state_dim + i) as u16)),
                Binding::Value(x) => Operand::Const(x),
            },
            NodeKind::Neg(x) => {
                let x = self.compile(x, depth);
                self.unary(UnKind::Neg, x, depth, &node.span)
            }
            NodeKind::Bin(op, lhs, rhs) => {
                let x = self.compile(lhs, depth);
                let y = self.compile(rhs, depth + 1);
                match op {
                    BinOp::Add => self.binary(BinKind::Add, x, y, depth, &node.span),
                    BinOp::Sub => self.binary(BinKind::Sub, x, y, depth, &node.span),
                    BinOp::Mul => self.binary(BinKind::Mul, x, y, depth, &node.span),
                    BinOp::Div => self.binary(BinKind::Div, x, y, depth, &node.span),
                    BinOp::Pow => self.power(x, y, depth, &node.span),
                }
            }
            NodeKind::Call(f, args) => {
                let x = self.compile(&args[0], depth);
                let kind = match f {
                    Func::Sin => UnKind::Sin,
                    Func::Cos => UnKind::Cos,
                    Func::Tan => UnKind::Tan,
                    Func::Exp => UnKind::Exp,
                    Func::Log => UnKind::Log,
                    Func::Sqrt => UnKind::Sqrt,
                    Func::Abs => UnKind::Abs,
                    Func::Tanh => UnKind::Tanh,
                    Func::Atan2 | Func::Min | Func::Max => {
                        let y = self.compile(&args[1], depth + 1);
                        let kind = match f {
                            Func::Atan2 => BinKind::Atan2,
                            Func::Min => BinKind::Min,
                            _ => BinKind::Max,
                        };
                        return self.binary(kind, x, y, depth, &node.span);
                    }
                };
                self.unary(kind, x, depth, &node.span)
            }
        }
    }

    fn unary(&mut self, k: UnKind, x: Operand, depth: usize, span: &Range<usize>) -> Operand {
        if let Operand::Const(c) = x {
            let v = un_value(k, c);
            if v.is_finite() {
                return Operand::Const(v);
            }
        }
        let a = self.register(x);
        let d = self.temp(depth);
        self.push(Ir::Un(k, d, a), span);
        Operand::Reg(d)
    }

    fn binary(
        &mut self,
        k: BinKind,
        x: Operand,
        y: Operand,
        depth: usize,
        span: &Range<usize>,
    ) -> Operand {
        if let (Operand::Const(cx), Operand::Const(cy)) = (x, y) {
            let v = bin_value(k, cx, cy);
            if v.is_finite() {
                return Operand::Const(v);
            }
        }
        let (a, b) = (self.register(x), self.register(y));
        let d = self.temp(depth);
        self.push(Ir::Bin(k, d, a, b), span);
        Operand::Reg(d)
    }

    /// x^y: an integer constant exponent becomes `Powi` (exact repeated multiplication, and a
    /// derivative that exists for negative x); another constant `PowK`; a varying one `Pow`.
    fn power(&mut self, x: Operand, y: Operand, depth: usize, span: &Range<usize>) -> Operand {
        match y {
            Operand::Const(k) if k.fract() == 0.0 && k.abs() <= 1024.0 => {
                let n = k as i32;
                if let Operand::Const(c) = x {
                    let v = powi_value(c, n);
                    if v.is_finite() {
                        return Operand::Const(v);
                    }
                }
                let a = self.register(x);
                let d = self.temp(depth);
                self.push(Ir::Powi(d, a, n), span);
                Operand::Reg(d)
            }
            Operand::Const(_) => self.binary(BinKind::PowK, x, y, depth, span),
            Operand::Reg(_) => self.binary(BinKind::Pow, x, y, depth, span),
        }
    }
}

impl Program {
    /// Parses and compiles `sources` (output i computes `sources[i]`) with names from `scope`.
    pub fn compile(sources: &[&str], scope: &Scope) -> Result<Program, ExprError> {
        let mut c = Compiler {
            ir: Vec::new(),
            origins: Vec::new(),
            consts: Vec::new(),
            temps: 0,
            state_dim: scope.state_dim(),
            expr: 0,
        };
        for (i, src) in sources.iter().enumerate() {
            c.expr = i;
            let node = parse(src, scope).map_err(|e| ExprError {
                expr: i,
                offset: e.offset,
                kind: e.kind,
            })?;
            let out = c.compile(&node, 0);
            let src_reg = c.register(out);
            c.push(Ir::Store(i, src_reg), &node.span);
        }
        let const_base = 1 + scope.state_dim() + scope.control_dim();
        let temp_base = const_base + c.consts.len();
        let regs = temp_base + c.temps;
        if regs > u16::MAX as usize || sources.len() > u16::MAX as usize {
            return Err(ExprError {
                expr: sources.len().saturating_sub(1),
                offset: 0,
                kind: ExprErrorKind::TooLarge,
            });
        }
        let at = |r: Reg| -> u16 {
            (match r {
                Reg::Input(i) => i as usize,
                Reg::Const(i) => const_base + i as usize,
                Reg::Temp(i) => temp_base + i as usize,
            }) as u16
        };
        let ops =
            c.ir.iter()
                .map(|ir| match *ir {
                    Ir::Bin(k, d, a, b) => {
                        let (d, a, b) = (at(d), at(a), at(b));
                        match k {
                            BinKind::Add => Op::Add(d, a, b),
                            BinKind::Sub => Op::Sub(d, a, b),
                            BinKind::Mul => Op::Mul(d, a, b),
                            BinKind::Div => Op::Div(d, a, b),
                            BinKind::Pow => Op::Pow(d, a, b),
                            BinKind::PowK => Op::PowK(d, a, b),
                            BinKind::Atan2 => Op::Atan2(d, a, b),
                            BinKind::Min => Op::Min(d, a, b),
                            BinKind::Max => Op::Max(d, a, b),
                        }
                    }
                    Ir::Un(k, d, a) => {
                        let (d, a) = (at(d), at(a));
                        match k {
                            UnKind::Neg => Op::Neg(d, a),
                            UnKind::Sin => Op::Sin(d, a),
                            UnKind::Cos => Op::Cos(d, a),
                            UnKind::Tan => Op::Tan(d, a),
                            UnKind::Exp => Op::Exp(d, a),
                            UnKind::Log => Op::Log(d, a),
                            UnKind::Sqrt => Op::Sqrt(d, a),
                            UnKind::Abs => Op::Abs(d, a),
                            UnKind::Tanh => Op::Tanh(d, a),
                        }
                    }
                    Ir::Powi(d, a, n) => Op::Powi(at(d), at(a), n),
                    Ir::Store(out, src) => Op::Store(out as u16, at(src)),
                })
                .collect();
        Ok(Program {
            ops,
            origins: c.origins,
            consts: c.consts,
            state_dim: scope.state_dim(),
            control_dim: scope.control_dim(),
            outputs: sources.len(),
            const_base,
            regs,
        })
    }

    /// Number of expressions (outputs).
    pub fn outputs(&self) -> usize {
        self.outputs
    }

    /// Number of instructions, for reports and benchmarks.
    pub fn len(&self) -> usize {
        self.ops.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }

    /// Fills the input and constant registers.
    fn load(&self, r: &mut [f64], t: f64, s: &[f64], a: &[f64]) {
        let (n, m) = (self.state_dim, self.control_dim);
        r[0] = t;
        r[1..1 + n].copy_from_slice(s);
        r[1 + n..1 + n + m].copy_from_slice(a);
        r[self.const_base..self.const_base + self.consts.len()].copy_from_slice(&self.consts);
    }

    /// Evaluates every expression at (t, s, a) into `out`.
    ///
    /// Panics if `s`, `a` or `out` has the wrong length (a caller bug, as with slices).
    pub fn eval(&self, t: f64, s: &[f64], a: &[f64], out: &mut [f64]) {
        assert_eq!(
            (s.len(), a.len(), out.len()),
            (self.state_dim, self.control_dim, self.outputs)
        );
        if self.regs <= INLINE_REGS {
            let mut r = [0.0; INLINE_REGS];
            self.run(&mut r, t, s, a, out);
        } else {
            let mut r = vec![0.0; self.regs];
            self.run(&mut r, t, s, a, out);
        }
    }

    #[inline(always)]
    fn run(&self, r: &mut [f64], t: f64, s: &[f64], a: &[f64], out: &mut [f64]) {
        self.load(r, t, s, a);
        for &op in &self.ops {
            exec(op, r, out);
        }
    }

    /// Evaluates every expression and its exact Jacobians at (t, s, a) by forward-mode
    /// automatic differentiation: `out` gets f, `dfds` ∂f/∂s (row-major outputs × n) and
    /// `dfda` ∂f/∂a (row-major outputs × m).
    ///
    /// Each register is a dual number v + Σ_k d_k ε_k with ε_k ε_l = 0, one ε per state and
    /// control; an instruction maps its operands' duals by the chain rule
    /// d(f(x, y)) = f_x dx + f_y dy.
    pub fn eval_jacobian(
        &self,
        t: f64,
        s: &[f64],
        a: &[f64],
        out: &mut [f64],
        dfds: &mut [f64],
        dfda: &mut [f64],
    ) {
        let (n, m, p) = (self.state_dim, self.control_dim, self.outputs);
        assert_eq!(
            (s.len(), a.len(), out.len(), dfds.len(), dfda.len()),
            (n, m, p, p * n, p * m)
        );
        let w = n + m;
        let mut v = vec![0.0; self.regs];
        // Row r of `d` holds the infinitesimal parts of register r.
        let mut d = vec![0.0; self.regs * w];
        self.load(&mut v, t, s, a);
        for k in 0..w {
            d[(1 + k) * w + k] = 1.0;
        }
        // d_dst = fx d_x + fy d_y, element by element (dst may equal x: each element is read
        // before it is written).
        let chain = |d: &mut [f64], dst: u16, x: u16, fx: f64, y: Option<(u16, f64)>| {
            let (dst, x) = (dst as usize * w, x as usize * w);
            match y {
                Some((y, fy)) => {
                    let y = y as usize * w;
                    for k in 0..w {
                        d[dst + k] = fx * d[x + k] + fy * d[y + k];
                    }
                }
                None => {
                    for k in 0..w {
                        d[dst + k] = fx * d[x + k];
                    }
                }
            }
        };
        for op in &self.ops {
            match *op {
                Op::Store(o, x) => {
                    let (o, x) = (o as usize, x as usize);
                    out[o] = v[x];
                    dfds[o * n..(o + 1) * n].copy_from_slice(&d[x * w..x * w + n]);
                    dfda[o * m..(o + 1) * m].copy_from_slice(&d[x * w + n..(x + 1) * w]);
                }
                Op::Powi(dst, x, k) => {
                    let xv = v[x as usize];
                    // d(x^k) = k x^(k−1) dx, finite for every x when k ≥ 1.
                    let fx = if k == 0 {
                        0.0
                    } else {
                        k as f64 * powi_value(xv, k - 1)
                    };
                    v[dst as usize] = powi_value(xv, k);
                    chain(&mut d, dst, x, fx, None);
                }
                Op::Add(dst, x, y)
                | Op::Sub(dst, x, y)
                | Op::Mul(dst, x, y)
                | Op::Div(dst, x, y)
                | Op::Pow(dst, x, y)
                | Op::PowK(dst, x, y)
                | Op::Atan2(dst, x, y)
                | Op::Min(dst, x, y)
                | Op::Max(dst, x, y) => {
                    let (xv, yv) = (v[x as usize], v[y as usize]);
                    let (val, fx, fy) = match *op {
                        Op::Add(..) => (xv + yv, 1.0, Some(1.0)),
                        Op::Sub(..) => (xv - yv, 1.0, Some(-1.0)),
                        Op::Mul(..) => (xv * yv, yv, Some(xv)),
                        Op::Div(..) => {
                            let q = xv / yv;
                            (q, 1.0 / yv, Some(-q / yv))
                        }
                        Op::Pow(..) => {
                            // d(x^y) = y x^(y−1) dx + x^y ln x dy.
                            let p = xv.powf(yv);
                            (p, yv * xv.powf(yv - 1.0), Some(p * xv.ln()))
                        }
                        // A constant exponent has no dy: no ln x, which a negative x lacks.
                        Op::PowK(..) => (xv.powf(yv), yv * xv.powf(yv - 1.0), None),
                        Op::Atan2(..) => {
                            // atan2(y, x) with y = xv, x = yv: d = (x dy − y dx)/(x² + y²).
                            let r2 = xv * xv + yv * yv;
                            (xv.atan2(yv), yv / r2, Some(-xv / r2))
                        }
                        // Ties take the first argument's derivative: a one-sided derivative.
                        Op::Min(..) => {
                            if xv <= yv {
                                (xv, 1.0, Some(0.0))
                            } else {
                                (yv, 0.0, Some(1.0))
                            }
                        }
                        _ => {
                            if xv >= yv {
                                (xv, 1.0, Some(0.0))
                            } else {
                                (yv, 0.0, Some(1.0))
                            }
                        }
                    };
                    v[dst as usize] = val;
                    chain(&mut d, dst, x, fx, fy.map(|fy| (y, fy)));
                }
                Op::Neg(dst, x)
                | Op::Sin(dst, x)
                | Op::Cos(dst, x)
                | Op::Tan(dst, x)
                | Op::Exp(dst, x)
                | Op::Log(dst, x)
                | Op::Sqrt(dst, x)
                | Op::Abs(dst, x)
                | Op::Tanh(dst, x) => {
                    let xv = v[x as usize];
                    let (val, fx) = match *op {
                        Op::Neg(..) => (-xv, -1.0),
                        Op::Sin(..) => {
                            let (s, c) = xv.sin_cos();
                            (s, c)
                        }
                        Op::Cos(..) => (xv.cos(), -xv.sin()),
                        Op::Tan(..) => {
                            let tv = xv.tan();
                            (tv, 1.0 + tv * tv)
                        }
                        Op::Exp(..) => {
                            let e = xv.exp();
                            (e, e)
                        }
                        Op::Log(..) => (xv.ln(), 1.0 / xv),
                        Op::Sqrt(..) => {
                            let r = xv.sqrt();
                            (r, 0.5 / r)
                        }
                        // |x|' = sign x, and 0 at the kink (the subgradient's midpoint).
                        Op::Abs(..) => (
                            xv.abs(),
                            if xv > 0.0 {
                                1.0
                            } else if xv < 0.0 {
                                -1.0
                            } else {
                                0.0
                            },
                        ),
                        _ => {
                            let th = xv.tanh();
                            (th, 1.0 - th * th)
                        }
                    };
                    v[dst as usize] = val;
                    chain(&mut d, dst, x, fx, None);
                }
            }
        }
    }

    /// Runs the program instruction by instruction and returns the first one whose result is
    /// not finite although its operands are: a division by zero, the log of a non-positive
    /// number, an overflow. `None` when every output is finite.
    pub fn find_non_finite(&self, t: f64, s: &[f64], a: &[f64]) -> Option<NonFinite> {
        let mut r = vec![0.0; self.regs];
        self.load(&mut r, t, s, a);
        for (op, origin) in self.ops.iter().zip(&self.origins) {
            let (dst, operands): (usize, Vec<f64>) = match *op {
                Op::Store(_, x) => {
                    if r[x as usize].is_finite() {
                        continue;
                    }
                    return Some(NonFinite {
                        expr: origin.expr,
                        span: origin.span.clone(),
                        what: format!("is {}", r[x as usize]),
                    });
                }
                Op::Add(d, x, y)
                | Op::Sub(d, x, y)
                | Op::Mul(d, x, y)
                | Op::Div(d, x, y)
                | Op::Pow(d, x, y)
                | Op::PowK(d, x, y)
                | Op::Atan2(d, x, y)
                | Op::Min(d, x, y)
                | Op::Max(d, x, y) => (d as usize, vec![r[x as usize], r[y as usize]]),
                Op::Powi(d, x, _)
                | Op::Neg(d, x)
                | Op::Sin(d, x)
                | Op::Cos(d, x)
                | Op::Tan(d, x)
                | Op::Exp(d, x)
                | Op::Log(d, x)
                | Op::Sqrt(d, x)
                | Op::Abs(d, x)
                | Op::Tanh(d, x) => (d as usize, vec![r[x as usize]]),
            };
            exec(*op, &mut r, &mut []);
            let value = r[dst];
            if value.is_finite() || operands.iter().any(|x| !x.is_finite()) {
                continue;
            }
            let what = match *op {
                Op::Div(..) if operands[1] == 0.0 => "divides by zero".to_string(),
                Op::Log(..) => format!("takes the log of {} (log needs x > 0)", operands[0]),
                Op::Sqrt(..) => format!(
                    "takes the square root of {} (sqrt needs x >= 0)",
                    operands[0]
                ),
                Op::Pow(..) | Op::PowK(..) | Op::Powi(..) => format!(
                    "raises {} to the power {} and gets {value}",
                    operands[0],
                    operands.get(1).map_or_else(
                        || match *op {
                            Op::Powi(_, _, k) => k.to_string(),
                            _ => String::new(),
                        },
                        |y| y.to_string()
                    )
                ),
                _ => format!("overflows to {value}"),
            };
            return Some(NonFinite {
                expr: origin.expr,
                span: origin.span.clone(),
                what,
            });
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Scope with states x, y, controls u and parameters k = 2, g = 9.81.
    fn scope() -> Scope {
        let mut s = Scope::new(2, 1);
        s.bind("x", Binding::State(0));
        s.bind("y", Binding::State(1));
        s.bind("u", Binding::Control(0));
        s.bind("k", Binding::Value(2.0));
        s.bind("g", Binding::Value(9.81));
        s
    }

    fn compile1(src: &str) -> Program {
        Program::compile(&[src], &scope()).unwrap()
    }

    fn value(src: &str, x: f64, y: f64, u: f64) -> f64 {
        let mut out = [0.0];
        compile1(src).eval(0.7, &[x, y], &[u], &mut out);
        out[0]
    }

    /// (f, ∂f/∂x, ∂f/∂y, ∂f/∂u) by automatic differentiation.
    fn gradient(src: &str, x: f64, y: f64, u: f64) -> [f64; 4] {
        let (mut out, mut ds, mut da) = ([0.0], [0.0; 2], [0.0]);
        compile1(src).eval_jacobian(0.7, &[x, y], &[u], &mut out, &mut ds, &mut da);
        [out[0], ds[0], ds[1], da[0]]
    }

    #[test]
    fn values_follow_precedence_and_the_functions() {
        let (x, y, u) = (0.3, -1.2, 0.5);
        let close =
            |a: f64, b: f64| assert!((a - b).abs() <= 1e-15 * b.abs().max(1.0), "{a} vs {b}");
        close(
            value("-g/k*sin(x) - 0.1*y + u/(k*k^2)", x, y, u),
            -9.81 / 2.0 * x.sin() - 0.1 * y + u / 8.0,
        );
        close(value("-x^2", x, y, u), -(x * x));
        close(value("2^-x", x, y, u), 2f64.powf(-x));
        close(value("2^3^2", x, y, u), 512.0);
        close(value("x - y - u", x, y, u), x - y - u);
        close(
            value("atan2(y, x) + min(x, y) * max(x, u)", x, y, u),
            y.atan2(x) + y * u,
        );
        close(
            value(
                "exp(x) * log(u) / sqrt(abs(y)) + tan(x) - tanh(y) + cos(u)",
                x,
                y,
                u,
            ),
            x.exp() * u.ln() / y.abs().sqrt() + x.tan() - y.tanh() + u.cos(),
        );
        close(
            value("t * 2 + pi - e", x, y, u),
            1.4 + std::f64::consts::PI - std::f64::consts::E,
        );
        close(value("1.5e-1 * x^0.5", x, y, u), 0.15 * x.powf(0.5));
        close(value("y^3", x, y, u), y.powi(3));
    }

    #[test]
    fn squares_are_the_same_bits_as_a_multiplication() {
        for x in [0.1, -0.7, 1.0 / 3.0, 12345.678] {
            assert_eq!(value("x^2", x, 0.0, 0.0).to_bits(), (x * x).to_bits());
        }
    }

    #[test]
    fn constants_and_parameters_are_folded_away() {
        // k*pi/2 + g^2 is one constant: the program is a single store.
        assert_eq!(compile1("k*pi/2 + g^2").len(), 1);
        // (k - 1)*x: one multiply and one store.
        assert_eq!(compile1("(k - 1)*x").len(), 2);
        // A non-finite constant is kept as an instruction for the target check to point at.
        let p = compile1("x + 1/(k - 2)");
        assert!(p.len() > 2);
    }

    #[test]
    fn derivatives_match_the_analytic_ones() {
        let (x, y, u) = (0.4, -0.9, 1.3);
        let cases: Vec<(&str, [f64; 4])> = vec![
            ("x*y + u", [x * y + u, y, x, 1.0]),
            ("x/y", [x / y, 1.0 / y, -x / (y * y), 0.0]),
            (
                "sin(x)*cos(y)",
                [
                    x.sin() * y.cos(),
                    x.cos() * y.cos(),
                    -x.sin() * y.sin(),
                    0.0,
                ],
            ),
            ("tan(x)", [x.tan(), 1.0 / (x.cos() * x.cos()), 0.0, 0.0]),
            (
                "exp(k*x)",
                [(2.0 * x).exp(), 2.0 * (2.0 * x).exp(), 0.0, 0.0],
            ),
            ("log(u)", [u.ln(), 0.0, 0.0, 1.0 / u]),
            ("sqrt(u)", [u.sqrt(), 0.0, 0.0, 0.5 / u.sqrt()]),
            ("abs(y)", [y.abs(), 0.0, -1.0, 0.0]),
            ("tanh(x)", [x.tanh(), 1.0 - x.tanh().powi(2), 0.0, 0.0]),
            (
                "atan2(y, x)",
                [y.atan2(x), -y / (x * x + y * y), x / (x * x + y * y), 0.0],
            ),
            ("min(x, y)", [y, 0.0, 1.0, 0.0]),
            ("max(x, y)", [x, 1.0, 0.0, 0.0]),
            ("y^3", [y.powi(3), 0.0, 3.0 * y * y, 0.0]),
            ("y^-2", [y.powi(-2), 0.0, -2.0 * y.powi(-3), 0.0]),
            ("u^1.5", [u.powf(1.5), 0.0, 0.0, 1.5 * u.sqrt()]),
            (
                "u^x",
                [u.powf(x), u.powf(x) * u.ln(), 0.0, x * u.powf(x - 1.0)],
            ),
            ("-x^2 + t", [-(x * x) + 0.7, -2.0 * x, 0.0, 0.0]),
            ("k", [2.0, 0.0, 0.0, 0.0]),
            ("y", [y, 0.0, 1.0, 0.0]),
        ];
        for (src, want) in cases {
            let got = gradient(src, x, y, u);
            for (g, w) in got.iter().zip(want) {
                assert!(
                    (g - w).abs() <= 1e-14 * w.abs().max(1.0),
                    "{src}: {got:?} vs {want:?}"
                );
            }
        }
    }

    #[test]
    fn the_dual_values_are_the_plain_values() {
        let src = "-g/k*sin(x) - 0.1*y^2 + u/(k*x)";
        let (x, y, u) = (0.25, 0.5, -0.75);
        assert_eq!(
            gradient(src, x, y, u)[0].to_bits(),
            value(src, x, y, u).to_bits()
        );
    }

    #[test]
    fn several_outputs_share_one_program_and_keep_their_order() {
        let p = Program::compile(&["y", "-g*sin(x) - y*y*y + u", "k"], &scope()).unwrap();
        let mut out = [0.0; 3];
        p.eval(0.0, &[0.5, 2.0], &[1.0], &mut out);
        assert_eq!(out, [2.0, -9.81 * 0.5f64.sin() - 8.0 + 1.0, 2.0]);
        let (mut ds, mut da) = ([0.0; 6], [0.0; 3]);
        p.eval_jacobian(0.0, &[0.5, 2.0], &[1.0], &mut out, &mut ds, &mut da);
        assert_eq!(ds, [0.0, 1.0, -9.81 * 0.5f64.cos(), -12.0, 0.0, 0.0]);
        assert_eq!(da, [0.0, 1.0, 0.0]);
    }

    #[test]
    fn large_programs_use_the_heap_register_file() {
        // Deep right-nested sums need one temporary per level: past the inline register file.
        let src = (0..60).fold("x".to_string(), |acc, _| format!("sin(y + {acc})"));
        let p = compile1(&src);
        assert!(p.regs > INLINE_REGS);
        let mut want = 0.3f64;
        for _ in 0..60 {
            want = (-0.2 + want).sin();
        }
        assert_eq!(value(&src, 0.3, -0.2, 0.0), want);
    }

    #[test]
    fn the_first_non_finite_instruction_is_found() {
        let p = Program::compile(&["y", "u + 3/(x*y) + 1"], &scope()).unwrap();
        let nf = p.find_non_finite(0.0, &[0.0, 1.0], &[0.0]).unwrap();
        assert_eq!(nf.expr, 1);
        assert_eq!(nf.span, 4..11);
        assert_eq!(nf.what, "divides by zero");
        let nf = compile1("1 + log(x)")
            .find_non_finite(0.0, &[0.0, 1.0], &[0.0])
            .unwrap();
        assert_eq!(nf.span, 4..10);
        assert!(nf.what.contains("log"));
        let nf = compile1("sqrt(y - 2)")
            .find_non_finite(0.0, &[0.0, 1.0], &[0.0])
            .unwrap();
        assert!(nf.what.contains("square root of -1"));
        assert_eq!(
            compile1("x/y").find_non_finite(0.0, &[0.0, 1.0], &[0.0]),
            None
        );
        // A constant that is already infinite is still caught.
        let nf = compile1("x + 1/(k - 2)")
            .find_non_finite(0.0, &[0.0, 1.0], &[0.0])
            .unwrap();
        assert_eq!(nf.what, "divides by zero");
    }

    /// Random expressions over x, y, u from smooth operations only (no abs, min, max: central
    /// differences are wrong at their kinks).
    fn smooth_expr() -> impl Strategy<Value = String> {
        let leaf = prop_oneof![
            Just("x".to_string()),
            Just("y".to_string()),
            Just("u".to_string()),
            Just("t".to_string()),
            (-3.0f64..3.0).prop_map(|c| format!("{c:.3}")),
        ];
        leaf.prop_recursive(5, 48, 2, |inner| {
            prop_oneof![
                (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("({a} + {b})")),
                (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("({a} - {b})")),
                (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("({a} * {b})")),
                (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("({a} / (2 + sin({b})))")),
                inner.clone().prop_map(|a| format!("sin({a})")),
                inner.clone().prop_map(|a| format!("cos({a})")),
                inner.clone().prop_map(|a| format!("tanh({a})")),
                inner.clone().prop_map(|a| format!("exp(tanh({a}))")),
                inner.clone().prop_map(|a| format!("sqrt(1 + {a}^2)")),
                inner.clone().prop_map(|a| format!("log(2 + cos({a}))")),
                inner.clone().prop_map(|a| format!("-{a}^3")),
                (inner.clone(), inner.clone())
                    .prop_map(|(a, b)| format!("atan2({a}, 3 + cos({b}))")),
                inner
                    .clone()
                    .prop_map(|a| format!("(1.5 + sin({a}))^(0.5 + 0.1*x)")),
            ]
        })
    }

    proptest! {
        #[test]
        fn ad_agrees_with_central_differences(
            src in smooth_expr(),
            p in prop::array::uniform3(-2.0f64..2.0),
        ) {
            let prog = compile1(&src);
            let (mut f, mut ds, mut da) = ([0.0], [0.0; 2], [0.0]);
            prog.eval_jacobian(0.3, &p[..2], &p[2..], &mut f, &mut ds, &mut da);
            prop_assume!(f[0].is_finite() && f[0].abs() < 1e6);
            let ad = [ds[0], ds[1], da[0]];
            for j in 0..3 {
                let cd = |h: f64| {
                    let (mut hi, mut lo) = (p, p);
                    hi[j] += h;
                    lo[j] -= h;
                    let (mut fh, mut fl) = ([0.0], [0.0]);
                    prog.eval(0.3, &hi[..2], &hi[2..], &mut fh);
                    prog.eval(0.3, &lo[..2], &lo[2..], &mut fl);
                    (fh[0] - fl[0]) / (2.0 * h)
                };
                let (c1, c2) = (cd(1e-4), cd(5e-5));
                // Richardson: the two estimates bracket the truth to O(h²); skip points where
                // they disagree (rapid curvature), which would test the differences, not AD.
                let scale = ad[j].abs().max(1.0);
                prop_assume!((c1 - c2).abs() < 1e-5 * scale);
                let richardson = (4.0 * c2 - c1) / 3.0;
                prop_assert!(
                    (ad[j] - richardson).abs() < 1e-6 * scale,
                    "{src}: d/d{j} AD {} vs CD {richardson}", ad[j]
                );
            }
        }
    }
}
