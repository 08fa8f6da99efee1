//! The blocks of the decoder, each with `new` (its tensors, by HF name, from a
//! `TensorSource`) and one `visit_params` walk over what it holds. The forward pass is
//! `Model::forward_hidden`.

use super::source::{linear, param, TensorSource};
use crate::error::Result;
use crate::model::config::{Config, Family};
use crate::model::linear::{Linear, Param};

/// A parameter as a walk over the model meets it, under its HF module path
/// (`model.layers.0.self_attn.q_proj`): one weight (the tensor `<path>.weight`) or a linear
/// layer (`<path>.weight`, `<path>.bias` when it has one, and its adapter).
#[derive(Clone, Copy)]
pub enum Part<'a> {
    Param(&'a Param),
    Linear(&'a Linear),
}

/// `Part` by mutable reference.
pub enum PartMut<'a> {
    Param(&'a mut Param),
    Linear(&'a mut Linear),
}

/// `visit_params` and `visit_params_mut` of a block from one list of its fields in walk
/// order; each field's name is its HF name. `param` is a `Param`, `maybe` an
/// `Option<Param>`, `linear` a `Linear` and `block` a block with its own walk.
macro_rules! walk {
    ($($kind:ident $field:ident),* $(,)?) => {
        /// Every parameter of the block under `prefix`, in the order of `tensor_shapes`.
        pub fn visit_params<'a>(&'a self, prefix: &str, f: &mut dyn FnMut(&str, Part<'a>)) {
            $( walk!(@ref $kind self.$field, &format!("{prefix}.{}", stringify!($field)), f); )*
        }

        /// `visit_params` by mutable reference.
        pub fn visit_params_mut<'a>(
            &'a mut self,
            prefix: &str,
            f: &mut dyn FnMut(&str, PartMut<'a>),
        ) {
            $( walk!(@mut $kind self.$field, &format!("{prefix}.{}", stringify!($field)), f); )*
        }
    };
    (@ref param $x:expr, $name:expr, $f:ident) => { $f($name, Part::Param(&$x)) };
    (@mut param $x:expr, $name:expr, $f:ident) => { $f($name, PartMut::Param(&mut $x)) };
    (@ref maybe $x:expr, $name:expr, $f:ident) => {
        if let Some(p) = &$x {
            $f($name, Part::Param(p))
        }
    };
    (@mut maybe $x:expr, $name:expr, $f:ident) => {
        if let Some(p) = &mut $x {
            $f($name, PartMut::Param(p))
        }
    };
    (@ref linear $x:expr, $name:expr, $f:ident) => { $f($name, Part::Linear(&$x)) };
    (@mut linear $x:expr, $name:expr, $f:ident) => { $f($name, PartMut::Linear(&mut $x)) };
    (@ref block $x:expr, $name:expr, $f:ident) => { $x.visit_params($name, &mut *$f) };
    (@mut block $x:expr, $name:expr, $f:ident) => { $x.visit_params_mut($name, &mut *$f) };
}

#[derive(Clone)]
pub struct Attention {
    pub q_proj: Linear,
    pub k_proj: Linear,
    pub v_proj: Linear,
    pub o_proj: Linear,
    /// Qwen3 only: RMSNorm over each head's D features of q and k.
    pub q_norm: Option<Param>,
    pub k_norm: Option<Param>,
}

impl Attention {
    pub(super) fn new(cfg: &Config, src: &mut dyn TensorSource, p: &str) -> Result<Self> {
        let c = cfg.hidden_size;
        let (h, kv, d) = (cfg.num_attention_heads, cfg.num_kv_heads(), cfg.head_dim());
        let qb = cfg.qkv_bias();
        let q_proj = linear(src, &format!("{p}.q_proj"), h * d, c, qb)?;
        let k_proj = linear(src, &format!("{p}.k_proj"), kv * d, c, qb)?;
        let v_proj = linear(src, &format!("{p}.v_proj"), kv * d, c, qb)?;
        let o_proj = linear(src, &format!("{p}.o_proj"), c, h * d, cfg.o_bias())?;
        let (q_norm, k_norm) = if cfg.family()? == Family::Qwen3 {
            (
                Some(param(src, &format!("{p}.q_norm"), &[d])?),
                Some(param(src, &format!("{p}.k_norm"), &[d])?),
            )
        } else {
            (None, None)
        };
        Ok(Attention {
            q_proj,
            k_proj,
            v_proj,
            o_proj,
            q_norm,
            k_norm,
        })
    }

    walk!(linear q_proj, linear k_proj, linear v_proj, linear o_proj, maybe q_norm, maybe k_norm);
}

#[derive(Clone)]
pub struct Mlp {
    pub gate_proj: Linear,
    pub up_proj: Linear,
    pub down_proj: Linear,
}

impl Mlp {
    pub(super) fn new(cfg: &Config, src: &mut dyn TensorSource, p: &str) -> Result<Self> {
        let (c, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Mlp {
            gate_proj: linear(src, &format!("{p}.gate_proj"), i, c, false)?,
            up_proj: linear(src, &format!("{p}.up_proj"), i, c, false)?,
            down_proj: linear(src, &format!("{p}.down_proj"), c, i, false)?,
        })
    }

    walk!(linear gate_proj, linear up_proj, linear down_proj);
}

#[derive(Clone)]
pub struct Layer {
    pub input_layernorm: Param,
    pub self_attn: Attention,
    pub post_attention_layernorm: Param,
    pub mlp: Mlp,
}

impl Layer {
    pub(super) fn new(cfg: &Config, src: &mut dyn TensorSource, p: &str) -> Result<Self> {
        let c = cfg.hidden_size;
        let input_layernorm = param(src, &format!("{p}.input_layernorm"), &[c])?;
        let post_attention_layernorm = param(src, &format!("{p}.post_attention_layernorm"), &[c])?;
        Ok(Layer {
            input_layernorm,
            self_attn: Attention::new(cfg, src, &format!("{p}.self_attn"))?,
            post_attention_layernorm,
            mlp: Mlp::new(cfg, src, &format!("{p}.mlp"))?,
        })
    }

    walk!(param input_layernorm, param post_attention_layernorm, block self_attn, block mlp);
}
