//! ACT's transformer as LeRobot builds it: `nn.MultiheadAttention` (packed `in_proj_weight`),
//! encoder and decoder layers with pre- or post-norm, position embeddings added to queries and
//! keys but not values. Tensors are batch-first (B, L, D); LeRobot's are (L, B, D), the same
//! arithmetic.

use candle_core::{Module, Tensor};
use candle_nn::{Init, LayerNorm, Linear, VarBuilder};

use super::config::{ActConfig, Activation};
use crate::error::Result;
use crate::kernels;

const LN_EPS: f64 = 1e-5;

fn linear(vb: VarBuilder, inp: usize, out: usize) -> Result<Linear> {
    Ok(Linear::new(
        vb.get_with_hints((out, inp), "weight", crate::nn::linear_init(inp))?,
        Some(vb.get_with_hints(out, "bias", Init::Const(0.0))?),
    ))
}

fn layer_norm(vb: VarBuilder, dim: usize) -> Result<LayerNorm> {
    Ok(LayerNorm::new(
        vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
        vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
        LN_EPS,
    ))
}

/// Applies a linear layer to (B, L, D) by flattening the leading dims into one GEMM.
fn apply(l: &Linear, x: &Tensor) -> Result<Tensor> {
    let (b, n, d) = x.dims3()?;
    let y = l.forward(&x.reshape((b * n, d))?)?;
    let out = y.dim(1)?;
    Ok(y.reshape((b, n, out))?)
}

/// `nn.MultiheadAttention` without dropout (inference).
#[derive(Debug, Clone)]
struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
}

impl Attention {
    fn new(vb: VarBuilder, dim: usize, heads: usize) -> Result<Self> {
        let w = vb.get_with_hints(
            (3 * dim, dim),
            "in_proj_weight",
            crate::nn::linear_init(dim),
        )?;
        let b = vb.get_with_hints(3 * dim, "in_proj_bias", Init::Const(0.0))?;
        let part = |i: usize| -> Result<Linear> {
            Ok(Linear::new(
                w.narrow(0, i * dim, dim)?.contiguous()?,
                Some(b.narrow(0, i * dim, dim)?.contiguous()?),
            ))
        };
        Ok(Self {
            q: part(0)?,
            k: part(1)?,
            v: part(2)?,
            out: linear(vb.pp("out_proj"), dim, dim)?,
            heads,
        })
    }

    /// softmax(q k^T / sqrt(d_head)) v over heads; q (B, Lq, D), k and v (B, Lk, D).
    fn forward(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let (b, lq, d) = q.dims3()?;
        let lk = k.dim(1)?;
        let hd = d / self.heads;
        let split = |x: Tensor, l: usize| -> Result<Tensor> {
            Ok(x.reshape((b, l, self.heads, hd))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let q = split(apply(&self.q, q)?, lq)?;
        let k = split(apply(&self.k, k)?, lk)?;
        let v = split(apply(&self.v, v)?, lk)?;
        let y = kernels::attention(&q, &k, &v, None, 1.0 / (hd as f64).sqrt(), 0.0)?;
        let y = y.transpose(1, 2)?.contiguous()?.reshape((b, lq, d))?;
        apply(&self.out, &y)
    }
}

#[derive(Debug, Clone)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
    activation: Activation,
}

impl FeedForward {
    fn new(vb: &VarBuilder, c: &ActConfig) -> Result<Self> {
        Ok(Self {
            linear1: linear(vb.pp("linear1"), c.dim_model, c.dim_feedforward)?,
            linear2: linear(vb.pp("linear2"), c.dim_feedforward, c.dim_model)?,
            activation: c.activation,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = apply(&self.linear1, x)?;
        let h = match self.activation {
            Activation::Relu => h.relu()?,
            Activation::Gelu => kernels::gelu_erf(&h)?,
        };
        apply(&self.linear2, &h)
    }
}

/// `ACTEncoderLayer`.
#[derive(Debug, Clone)]
pub struct EncoderLayer {
    attn: Attention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    pre_norm: bool,
}

impl EncoderLayer {
    /// Keys `self_attn.*`, `linear1/2`, `norm1/2` under `vb`.
    pub fn new(vb: VarBuilder, c: &ActConfig) -> Result<Self> {
        Ok(Self {
            attn: Attention::new(vb.pp("self_attn"), c.dim_model, c.n_heads)?,
            ff: FeedForward::new(&vb, c)?,
            norm1: layer_norm(vb.pp("norm1"), c.dim_model)?,
            norm2: layer_norm(vb.pp("norm2"), c.dim_model)?,
            pre_norm: c.pre_norm,
        })
    }

    /// x (B, L, D), pos (1 or B, L, D).
    pub fn forward(&self, x: &Tensor, pos: &Tensor) -> Result<Tensor> {
        let skip = x.clone();
        let h = if self.pre_norm {
            self.norm1.forward(x)?
        } else {
            x.clone()
        };
        let qk = h.broadcast_add(pos)?;
        let x = (skip + self.attn.forward(&qk, &qk, &h)?)?;
        if self.pre_norm {
            let y = self.ff.forward(&self.norm2.forward(&x)?)?;
            Ok((x + y)?)
        } else {
            let x = self.norm1.forward(&x)?;
            let y = (&x + self.ff.forward(&x)?)?;
            Ok(self.norm2.forward(&y)?)
        }
    }
}

/// `ACTDecoderLayer`.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    self_attn: Attention,
    cross_attn: Attention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    pre_norm: bool,
}

impl DecoderLayer {
    /// Keys `self_attn.*`, `multihead_attn.*`, `linear1/2`, `norm1/2/3` under `vb`.
    pub fn new(vb: VarBuilder, c: &ActConfig) -> Result<Self> {
        Ok(Self {
            self_attn: Attention::new(vb.pp("self_attn"), c.dim_model, c.n_heads)?,
            cross_attn: Attention::new(vb.pp("multihead_attn"), c.dim_model, c.n_heads)?,
            ff: FeedForward::new(&vb, c)?,
            norm1: layer_norm(vb.pp("norm1"), c.dim_model)?,
            norm2: layer_norm(vb.pp("norm2"), c.dim_model)?,
            norm3: layer_norm(vb.pp("norm3"), c.dim_model)?,
            pre_norm: c.pre_norm,
        })
    }

    /// x (B, k, D) queries with `pos` (1, k, D); `memory` (B, L, D) the encoder's output,
    /// `memory_pos` (1, L, D) its position embedding.
    pub fn forward(
        &self,
        x: &Tensor,
        pos: &Tensor,
        memory: &Tensor,
        memory_pos: &Tensor,
    ) -> Result<Tensor> {
        let pre = self.pre_norm;
        let skip = x.clone();
        let h = if pre {
            self.norm1.forward(x)?
        } else {
            x.clone()
        };
        let qk = h.broadcast_add(pos)?;
        let mut x = (skip + self.self_attn.forward(&qk, &qk, &h)?)?;
        let h = if pre {
            self.norm2.forward(&x)?
        } else {
            x = self.norm1.forward(&x)?;
            x.clone()
        };
        let keys = memory.broadcast_add(memory_pos)?;
        let y = self
            .cross_attn
            .forward(&h.broadcast_add(pos)?, &keys, memory)?;
        x = (x + y)?;
        let h = if pre {
            self.norm3.forward(&x)?
        } else {
            x = self.norm2.forward(&x)?;
            x.clone()
        };
        let x = (x + self.ff.forward(&h)?)?;
        Ok(if pre { x } else { self.norm3.forward(&x)? })
    }
}

/// A final LayerNorm (the encoder's with pre-norm, the decoder's always).
pub fn final_norm(vb: VarBuilder, dim: usize) -> Result<LayerNorm> {
    layer_norm(vb, dim)
}
