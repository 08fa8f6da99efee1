//! The compiled form: a flat list of register instructions over f64, run as plain numbers for
//! the integrator and as dual numbers for the Jacobians.
//!
//! Register file: `[t | s_0 … s_{n−1} | a_0 … a_{m−1} | constants | outputs | temporaries]`.
//! Constant sub-expressions are folded at compile time; temporaries are allocated by tree
//! depth, so a program needs only as many as its deepest expression; each expression's last
//! instruction writes its output register directly. `p*q + c`, `p*q - c` and `c - p*q` are one
//! instruction each (rounded twice, as written: never a fused multiply-add, so a file
//! reproduces Rust code that writes the same formula bit for bit).
//!
//! Long because the compiler, the instruction set and its two interpreters (f64 and dual)
//! must change together, instruction by instruction; most of the rest is its tests.

use std::ops::Range;

use super::parse::{parse, BinOp, Node, NodeKind};
use super::{Binding, ExprError, ExprErrorKind, Func, Scope};

/// Register-file sizes kept on the stack (powers of two: indices are masked, so the hot loop
/// needs no bounds checks); larger programs use the heap.
const INLINE_SIZES: [usize; 3] = [16, 32, 64];

/// One instruction `dst = f(operands)`; fields are register indices, `dst` first.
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
    /// (dst, p, q, c): p*q + c.
    MulAdd(u16, u16, u16, u16),
    /// (dst, p, q, c): p*q − c.
    MulSub(u16, u16, u16, u16),
    /// (dst, p, q, c): c − p*q.
    SubMul(u16, u16, u16, u16),
    Mov(u16, u16),
    Neg(u16, u16),
    Sin(u16, u16),
    Cos(u16, u16),
    Tan(u16, u16),
    Exp(u16, u16),
    Log(u16, u16),
    Sqrt(u16, u16),
    Abs(u16, u16),
    Tanh(u16, u16),
}

/// A register before layout: constants, outputs and temporaries get their indices once all
/// are known.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Reg {
    Input(u16),
    Const(u16),
    Out(u16),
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
    /// The register file before inputs are loaded: constants in place, zeros elsewhere;
    /// padded to the inline size that holds it.
    template: Vec<f64>,
    state_dim: usize,
    control_dim: usize,
    outputs: usize,
    /// First output register.
    out_base: usize,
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
    Mov,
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

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TriKind {
    MulAdd,
    MulSub,
    SubMul,
}

/// An instruction before register layout.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Ir {
    Bin(BinKind, Reg, Reg, Reg),
    Un(UnKind, Reg, Reg),
    Powi(Reg, Reg, i32),
    Tri(TriKind, Reg, Reg, Reg, Reg),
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
        UnKind::Mov => x,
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

/// Runs one instruction on the register file `r`. Every index is `& mask`: with a constant
/// power-of-two mask below `r.len()` the compiler drops the bounds checks; `usize::MAX` keeps
/// them (the heap path). Indices never exceed the mask: the compiler laid them out below it.
#[inline(always)]
fn exec(op: Op, r: &mut [f64], mask: usize) {
    let i = |x: u16| x as usize & mask;
    match op {
        Op::Add(d, x, y) => r[i(d)] = r[i(x)] + r[i(y)],
        Op::Sub(d, x, y) => r[i(d)] = r[i(x)] - r[i(y)],
        Op::Mul(d, x, y) => r[i(d)] = r[i(x)] * r[i(y)],
        Op::Div(d, x, y) => r[i(d)] = r[i(x)] / r[i(y)],
        Op::Pow(d, x, y) | Op::PowK(d, x, y) => r[i(d)] = r[i(x)].powf(r[i(y)]),
        Op::Powi(d, x, n) => r[i(d)] = powi_value(r[i(x)], n),
        Op::Atan2(d, x, y) => r[i(d)] = r[i(x)].atan2(r[i(y)]),
        Op::Min(d, x, y) => r[i(d)] = r[i(x)].min(r[i(y)]),
        Op::Max(d, x, y) => r[i(d)] = r[i(x)].max(r[i(y)]),
        Op::MulAdd(d, p, q, c) => r[i(d)] = r[i(p)] * r[i(q)] + r[i(c)],
        Op::MulSub(d, p, q, c) => r[i(d)] = r[i(p)] * r[i(q)] - r[i(c)],
        Op::SubMul(d, p, q, c) => r[i(d)] = r[i(c)] - r[i(p)] * r[i(q)],
        Op::Mov(d, x) => r[i(d)] = r[i(x)],
        Op::Neg(d, x) => r[i(d)] = -r[i(x)],
        Op::Sin(d, x) => r[i(d)] = r[i(x)].sin(),
        Op::Cos(d, x) => r[i(d)] = r[i(x)].cos(),
        Op::Tan(d, x) => r[i(d)] = r[i(x)].tan(),
        Op::Exp(d, x) => r[i(d)] = r[i(x)].exp(),
        Op::Log(d, x) => r[i(d)] = r[i(x)].ln(),
        Op::Sqrt(d, x) => r[i(d)] = r[i(x)].sqrt(),
        Op::Abs(d, x) => r[i(d)] = r[i(x)].abs(),
        Op::Tanh(d, x) => r[i(d)] = r[i(x)].tanh(),
    }
}

/// The destination and operand registers of an instruction.
fn registers(op: Op) -> (u16, [Option<u16>; 3]) {
    match op {
        Op::Add(d, x, y)
        | Op::Sub(d, x, y)
        | Op::Mul(d, x, y)
        | Op::Div(d, x, y)
        | Op::Pow(d, x, y)
        | Op::PowK(d, x, y)
        | Op::Atan2(d, x, y)
        | Op::Min(d, x, y)
        | Op::Max(d, x, y) => (d, [Some(x), Some(y), None]),
        Op::MulAdd(d, p, q, c) | Op::MulSub(d, p, q, c) | Op::SubMul(d, p, q, c) => {
            (d, [Some(p), Some(q), Some(c)])
        }
        Op::Powi(d, x, _)
        | Op::Mov(d, x)
        | Op::Neg(d, x)
        | Op::Sin(d, x)
        | Op::Cos(d, x)
        | Op::Tan(d, x)
        | Op::Exp(d, x)
        | Op::Log(d, x)
        | Op::Sqrt(d, x)
        | Op::Abs(d, x)
        | Op::Tanh(d, x) => (d, [Some(x), None, None]),
    }
}

/// The value of an instruction and its partial derivatives with respect to each operand
/// (in the order of [`registers`]), for forward-mode differentiation.
fn value_and_partials(op: Op, x: [f64; 3]) -> (f64, [f64; 3]) {
    let [a, b, c] = x;
    match op {
        Op::Add(..) => (a + b, [1.0, 1.0, 0.0]),
        Op::Sub(..) => (a - b, [1.0, -1.0, 0.0]),
        Op::Mul(..) => (a * b, [b, a, 0.0]),
        Op::Div(..) => {
            let q = a / b;
            (q, [1.0 / b, -q / b, 0.0])
        }
        Op::Pow(..) => {
            // d(x^y) = y x^(y−1) dx + x^y ln x dy.
            let p = a.powf(b);
            (p, [b * a.powf(b - 1.0), p * a.ln(), 0.0])
        }
        // A constant exponent has no dy term: no ln x, which a negative x lacks.
        Op::PowK(..) => (a.powf(b), [b * a.powf(b - 1.0), 0.0, 0.0]),
        Op::Powi(_, _, k) => {
            // d(x^k) = k x^(k−1) dx, finite for every x when k ≥ 1.
            let fx = if k == 0 {
                0.0
            } else {
                k as f64 * powi_value(a, k - 1)
            };
            (powi_value(a, k), [fx, 0.0, 0.0])
        }
        Op::Atan2(..) => {
            // atan2(y, x) with y = a, x = b: d = (x dy − y dx)/(x² + y²).
            let r2 = a * a + b * b;
            (a.atan2(b), [b / r2, -a / r2, 0.0])
        }
        // Ties take the first argument's derivative: a one-sided derivative.
        Op::Min(..) => {
            if a <= b {
                (a, [1.0, 0.0, 0.0])
            } else {
                (b, [0.0, 1.0, 0.0])
            }
        }
        Op::Max(..) => {
            if a >= b {
                (a, [1.0, 0.0, 0.0])
            } else {
                (b, [0.0, 1.0, 0.0])
            }
        }
        Op::MulAdd(..) => (a * b + c, [b, a, 1.0]),
        Op::MulSub(..) => (a * b - c, [b, a, -1.0]),
        Op::SubMul(..) => (c - a * b, [-b, -a, 1.0]),
        Op::Mov(..) => (a, [1.0, 0.0, 0.0]),
        Op::Neg(..) => (-a, [-1.0, 0.0, 0.0]),
        Op::Sin(..) => {
            let (s, co) = a.sin_cos();
            (s, [co, 0.0, 0.0])
        }
        Op::Cos(..) => (a.cos(), [-a.sin(), 0.0, 0.0]),
        Op::Tan(..) => {
            let t = a.tan();
            (t, [1.0 + t * t, 0.0, 0.0])
        }
        Op::Exp(..) => {
            let e = a.exp();
            (e, [e, 0.0, 0.0])
        }
        Op::Log(..) => (a.ln(), [1.0 / a, 0.0, 0.0]),
        Op::Sqrt(..) => {
            let r = a.sqrt();
            (r, [0.5 / r, 0.0, 0.0])
        }
        // |x|' = sign x, and 0 at the kink (the subgradient's midpoint).
        Op::Abs(..) => {
            let s = if a > 0.0 {
                1.0
            } else if a < 0.0 {
                -1.0
            } else {
                0.0
            };
            (a.abs(), [s, 0.0, 0.0])
        }
        Op::Tanh(..) => {
            let t = a.tanh();
            (t, [1.0 - t * t, 0.0, 0.0])
        }
    }
}

/// `p*q` as its factors.
fn as_product(n: &Node) -> Option<(&Node, &Node)> {
    match &n.kind {
        NodeKind::Bin(BinOp::Mul, p, q) => Some((p, q)),
        _ => None,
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

    /// Where an instruction at `depth` writes: the output register for an expression's root,
    /// a temporary otherwise.
    fn dest(&mut self, depth: usize, out: Option<Reg>) -> Reg {
        out.unwrap_or_else(|| {
            self.temps = self.temps.max(depth + 1);
            Reg::Temp(depth as u16)
        })
    }

    /// Compiles `node` so that it uses temporaries `depth..` only and, when `out` is given,
    /// leaves its value there if it emits an instruction. Folds constant subtrees whose value
    /// is finite (a non-finite one stays an instruction, so that the check at the target can
    /// point at it).
    fn compile(&mut self, node: &Node, depth: usize, out: Option<Reg>) -> Operand {
        match &node.kind {
            NodeKind::Num(x) => Operand::Const(*x),
            NodeKind::Var(b) => match *b {
                Binding::Time => Operand::Reg(Reg::Input(0)),
                Binding::State(i) => Operand::Reg(Reg::Input((1 + i) as u16)),
                Binding::Control(i) => Operand::Reg(Reg::Input((1 + self.state_dim + i) as u16)),
                Binding::Value(x) => Operand::Const(x),
            },
            NodeKind::Neg(x) => {
                let x = self.compile(x, depth, None);
                self.unary(UnKind::Neg, x, depth, out, &node.span)
            }
            NodeKind::Bin(op, lhs, rhs) => {
                let product = as_product;
                let fused = match op {
                    BinOp::Add => product(lhs)
                        .map(|pq| (TriKind::MulAdd, pq, &**rhs, true))
                        .or_else(|| product(rhs).map(|pq| (TriKind::MulAdd, pq, &**lhs, false))),
                    BinOp::Sub => product(lhs)
                        .map(|pq| (TriKind::MulSub, pq, &**rhs, true))
                        .or_else(|| product(rhs).map(|pq| (TriKind::SubMul, pq, &**lhs, false))),
                    _ => None,
                };
                if let Some((kind, (p, q), c, product_first)) = fused {
                    return self.fused(kind, p, q, c, product_first, depth, out, &node.span);
                }
                let x = self.compile(lhs, depth, None);
                let y = self.compile(rhs, depth + 1, None);
                let kind = match op {
                    BinOp::Add => BinKind::Add,
                    BinOp::Sub => BinKind::Sub,
                    BinOp::Mul => BinKind::Mul,
                    BinOp::Div => BinKind::Div,
                    BinOp::Pow => return self.power(x, y, depth, out, &node.span),
                };
                self.binary(kind, x, y, depth, out, &node.span)
            }
            NodeKind::Call(f, args) => {
                let x = self.compile(&args[0], depth, None);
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
                        let y = self.compile(&args[1], depth + 1, None);
                        let kind = match f {
                            Func::Atan2 => BinKind::Atan2,
                            Func::Min => BinKind::Min,
                            _ => BinKind::Max,
                        };
                        return self.binary(kind, x, y, depth, out, &node.span);
                    }
                };
                self.unary(kind, x, depth, out, &node.span)
            }
        }
    }

    /// `p*q ± c` or `c − p*q` as one instruction; `product_first` says which side of the
    /// sum the product was written on (evaluation order does not matter: no side effects).
    #[allow(clippy::too_many_arguments)]
    fn fused(
        &mut self,
        kind: TriKind,
        p: &Node,
        q: &Node,
        c: &Node,
        product_first: bool,
        depth: usize,
        out: Option<Reg>,
        span: &Range<usize>,
    ) -> Operand {
        let (base, cd) = if product_first {
            (depth, depth + 2)
        } else {
            (depth + 1, depth)
        };
        // The non-product side first when written first, so temporaries never overlap.
        let cv = if product_first {
            None
        } else {
            Some(self.compile(c, cd, None))
        };
        let pv = self.compile(p, base, None);
        let qv = self.compile(q, base + 1, None);
        let cv = match cv {
            Some(v) => v,
            None => self.compile(c, cd, None),
        };
        if let (Operand::Const(pc), Operand::Const(qc)) = (pv, qv) {
            // A constant product: an ordinary sum or difference with its value.
            let pq = pc * qc;
            if pq.is_finite() {
                let (k, x, y) = match kind {
                    TriKind::MulAdd => (BinKind::Add, Operand::Const(pq), cv),
                    TriKind::MulSub => (BinKind::Sub, Operand::Const(pq), cv),
                    TriKind::SubMul => (BinKind::Sub, cv, Operand::Const(pq)),
                };
                return self.binary(k, x, y, depth, out, span);
            }
        }
        if let (Operand::Const(pc), Operand::Const(qc), Operand::Const(cc)) = (pv, qv, cv) {
            let v = match kind {
                TriKind::MulAdd => pc * qc + cc,
                TriKind::MulSub => pc * qc - cc,
                TriKind::SubMul => cc - pc * qc,
            };
            if v.is_finite() {
                return Operand::Const(v);
            }
        }
        let (pr, qr, cr) = (self.register(pv), self.register(qv), self.register(cv));
        let d = self.dest(depth, out);
        self.push(Ir::Tri(kind, d, pr, qr, cr), span);
        Operand::Reg(d)
    }

    fn unary(
        &mut self,
        k: UnKind,
        x: Operand,
        depth: usize,
        out: Option<Reg>,
        span: &Range<usize>,
    ) -> Operand {
        if let Operand::Const(c) = x {
            let v = un_value(k, c);
            if v.is_finite() {
                return Operand::Const(v);
            }
        }
        let a = self.register(x);
        let d = self.dest(depth, out);
        self.push(Ir::Un(k, d, a), span);
        Operand::Reg(d)
    }

    fn binary(
        &mut self,
        k: BinKind,
        x: Operand,
        y: Operand,
        depth: usize,
        out: Option<Reg>,
        span: &Range<usize>,
    ) -> Operand {
        if let (Operand::Const(cx), Operand::Const(cy)) = (x, y) {
            let v = bin_value(k, cx, cy);
            if v.is_finite() {
                return Operand::Const(v);
            }
        }
        let (a, b) = (self.register(x), self.register(y));
        let d = self.dest(depth, out);
        self.push(Ir::Bin(k, d, a, b), span);
        Operand::Reg(d)
    }

    /// x^y: an integer constant exponent becomes `Powi` (exact repeated multiplication, and a
    /// derivative that exists for negative x); another constant `PowK`; a varying one `Pow`.
    fn power(
        &mut self,
        x: Operand,
        y: Operand,
        depth: usize,
        out: Option<Reg>,
        span: &Range<usize>,
    ) -> Operand {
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
                let d = self.dest(depth, out);
                self.push(Ir::Powi(d, a, n), span);
                Operand::Reg(d)
            }
            Operand::Const(_) => self.binary(BinKind::PowK, x, y, depth, out, span),
            Operand::Reg(_) => self.binary(BinKind::Pow, x, y, depth, out, span),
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
            let out = Reg::Out(i as u16);
            match c.compile(&node, 0, Some(out)) {
                Operand::Reg(r) if r == out => {}
                // A bare name or a constant: copy it into the output.
                v => {
                    let r = c.register(v);
                    c.push(Ir::Un(UnKind::Mov, out, r), &node.span);
                }
            }
        }
        let const_base = 1 + scope.state_dim() + scope.control_dim();
        let out_base = const_base + c.consts.len();
        let temp_base = out_base + sources.len();
        let regs = temp_base + c.temps;
        if regs > u16::MAX as usize {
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
                Reg::Out(i) => out_base + i as usize,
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
                            UnKind::Mov => Op::Mov(d, a),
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
                    Ir::Tri(k, d, p, q, r) => {
                        let (d, p, q, r) = (at(d), at(p), at(q), at(r));
                        match k {
                            TriKind::MulAdd => Op::MulAdd(d, p, q, r),
                            TriKind::MulSub => Op::MulSub(d, p, q, r),
                            TriKind::SubMul => Op::SubMul(d, p, q, r),
                        }
                    }
                })
                .collect();
        let size = INLINE_SIZES
            .into_iter()
            .find(|&s| regs <= s)
            .unwrap_or(regs);
        let mut template = vec![0.0; size];
        template[const_base..out_base].copy_from_slice(&c.consts);
        Ok(Program {
            ops,
            origins: c.origins,
            template,
            state_dim: scope.state_dim(),
            control_dim: scope.control_dim(),
            outputs: sources.len(),
            out_base,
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

    /// Fills the input registers of a register file that starts as the template.
    #[inline(always)]
    fn load(&self, r: &mut [f64], mask: usize, t: f64, s: &[f64], a: &[f64]) {
        r[0] = t;
        for (i, &x) in s.iter().enumerate() {
            r[(1 + i) & mask] = x;
        }
        for (i, &x) in a.iter().enumerate() {
            r[(1 + self.state_dim + i) & mask] = x;
        }
    }

    /// Evaluates every expression at (t, s, a) into `out`.
    ///
    /// Panics if `s`, `a` or `out` has the wrong length (a caller bug, as with slices).
    pub fn eval(&self, t: f64, s: &[f64], a: &[f64], out: &mut [f64]) {
        assert!(
            s.len() == self.state_dim && a.len() == self.control_dim && out.len() == self.outputs,
            "expected {} states, {} controls, {} outputs",
            self.state_dim,
            self.control_dim,
            self.outputs
        );
        match self.template.len() {
            16 => self.run_inline::<16>(t, s, a, out),
            32 => self.run_inline::<32>(t, s, a, out),
            64 => self.run_inline::<64>(t, s, a, out),
            _ => {
                let mut r = self.template.clone();
                self.run(&mut r, usize::MAX, t, s, a, out);
            }
        }
    }

    fn run_inline<const N: usize>(&self, t: f64, s: &[f64], a: &[f64], out: &mut [f64]) {
        let mut r = [0.0; N];
        r.copy_from_slice(&self.template[..N]);
        self.run(&mut r, N - 1, t, s, a, out);
    }

    #[inline(always)]
    fn run(&self, r: &mut [f64], mask: usize, t: f64, s: &[f64], a: &[f64], out: &mut [f64]) {
        self.load(r, mask, t, s, a);
        for &op in &self.ops {
            exec(op, r, mask);
        }
        for (i, o) in out.iter_mut().enumerate() {
            *o = r[(self.out_base + i) & mask];
        }
    }

    /// Evaluates every expression and its exact Jacobians at (t, s, a) by forward-mode
    /// automatic differentiation: `out` gets f, `dfds` ∂f/∂s (row-major outputs × n) and
    /// `dfda` ∂f/∂a (row-major outputs × m).
    ///
    /// Each register is a dual number v + Σ_k d_k ε_k with ε_k ε_l = 0, one ε per state and
    /// control; an instruction maps its operands' duals by the chain rule
    /// d f(x, y, z) = f_x dx + f_y dy + f_z dz.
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
        assert!(
            s.len() == n
                && a.len() == m
                && out.len() == p
                && dfds.len() == p * n
                && dfda.len() == p * m,
            "expected {n} states, {m} controls, {p} outputs and {p}x{n}, {p}x{m} Jacobians"
        );
        let w = n + m;
        let mut v = self.template.clone();
        self.load(&mut v, usize::MAX, t, s, a);
        // Row r of `d` holds the infinitesimal parts of register r.
        let mut d = vec![0.0; v.len() * w];
        for k in 0..w {
            d[(1 + k) * w + k] = 1.0;
        }
        let mut row = vec![0.0; w];
        for &op in &self.ops {
            let (dst, regs) = registers(op);
            let x = regs.map(|r| r.map_or(0.0, |r| v[r as usize]));
            let (val, partials) = value_and_partials(op, x);
            // Into a scratch row first: dst may be one of the operands.
            row.iter_mut().for_each(|e| *e = 0.0);
            for (r, f) in regs.iter().zip(partials) {
                if let Some(r) = r {
                    let src = &d[*r as usize * w..(*r as usize + 1) * w];
                    row.iter_mut().zip(src).for_each(|(e, s)| *e += f * s);
                }
            }
            v[dst as usize] = val;
            d[dst as usize * w..(dst as usize + 1) * w].copy_from_slice(&row);
        }
        for o in 0..p {
            let x = self.out_base + o;
            out[o] = v[x];
            dfds[o * n..(o + 1) * n].copy_from_slice(&d[x * w..x * w + n]);
            dfda[o * m..(o + 1) * m].copy_from_slice(&d[x * w + n..(x + 1) * w]);
        }
    }

    /// Runs the program instruction by instruction and returns the first one whose result is
    /// not finite although its operands are: a division by zero, the log of a non-positive
    /// number, an overflow. `None` when every output is finite.
    pub fn find_non_finite(&self, t: f64, s: &[f64], a: &[f64]) -> Option<NonFinite> {
        let mut r = self.template.clone();
        self.load(&mut r, usize::MAX, t, s, a);
        for (&op, origin) in self.ops.iter().zip(&self.origins) {
            let (dst, regs) = registers(op);
            let operands: Vec<f64> = regs.iter().flatten().map(|&x| r[x as usize]).collect();
            exec(op, &mut r, usize::MAX);
            let value = r[dst as usize];
            if value.is_finite() || operands.iter().any(|x| !x.is_finite()) {
                continue;
            }
            let what = match op {
                Op::Div(..) if operands[1] == 0.0 => "divides by zero".to_string(),
                Op::Log(..) => format!("takes the log of {} (log needs x > 0)", operands[0]),
                Op::Sqrt(..) => format!(
                    "takes the square root of {} (sqrt needs x >= 0)",
                    operands[0]
                ),
                Op::Pow(..) | Op::PowK(..) => format!(
                    "raises {} to the power {} and gets {value}",
                    operands[0], operands[1]
                ),
                Op::Powi(_, _, k) => {
                    format!("raises {} to the power {k} and gets {value}", operands[0])
                }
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
    fn constants_are_folded_and_products_fused() {
        // k*pi/2 + g^2 is one constant, copied into the output.
        assert_eq!(compile1("k*pi/2 + g^2").len(), 1);
        // (k - 1)*x: one multiply, straight into the output.
        assert_eq!(compile1("(k - 1)*x").len(), 1);
        // Detumbling's form: a product, a multiply-add, a division.
        assert_eq!(compile1("((k - g)*x*y + u)/g").len(), 3);
        // A non-finite constant is kept as an instruction for the target check to point at.
        assert!(compile1("x + 1/(k - 2)").len() >= 2);
        // Fused or not, the same roundings: (x*y) + u, not fma(x, y, u).
        let (x, y, u) = (0.1, 0.7, -0.07);
        assert_eq!(value("x*y + u", x, y, u).to_bits(), (x * y + u).to_bits());
        assert_eq!(value("u + x*y", x, y, u).to_bits(), (u + x * y).to_bits());
        assert_eq!(value("x*y - u", x, y, u).to_bits(), (x * y - u).to_bits());
        assert_eq!(value("u - x*y", x, y, u).to_bits(), (u - x * y).to_bits());
        assert_eq!(value("2*k + u", x, y, u), 4.0 + u);
    }

    #[test]
    fn derivatives_match_the_analytic_ones() {
        let (x, y, u) = (0.4, -0.9, 1.3);
        let cases: Vec<(&str, [f64; 4])> = vec![
            ("x*y + u", [x * y + u, y, x, 1.0]),
            ("u - x*y", [u - x * y, -y, -x, 1.0]),
            ("x*y - u", [x * y - u, y, x, -1.0]),
            (
                "sin(x)*y + x*u",
                [x.sin() * y + x * u, x.cos() * y + u, x.sin(), x],
            ),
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
        assert!(p.regs > 64);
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
