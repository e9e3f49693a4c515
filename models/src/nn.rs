//! Building blocks shared by both networks: dense layers that flatten leading dims into one
//! GEMM, layer norm, and the two transformer blocks of the reference (multi-query for the
//! planner, ViT-style for the policy). Layer norm, attention, GELU and dropout are samtm's own
//! fused kernels with analytic backward passes (`crate::kernels`), the same in training and
//! inference.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Init, VarBuilder};

use crate::error::Result;
use crate::kernels;

/// Linear layer `y = x W^T + b` over the last dim, one fused node (`kernels::linear`): any
/// leading dims are one GEMM.
#[derive(Debug, Clone)]
pub(crate) struct Dense {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Dense {
    /// Loads `weight` (out, in) and, if `bias`, `bias` (out) under `vb`.
    pub(crate) fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", linear_init(in_dim))?;
        let bias = if bias {
            let bound = 1.0 / (in_dim as f64).sqrt();
            Some(vb.get_with_hints(
                out_dim,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    pub(crate) fn from_parts(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    pub(crate) fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// `y + b` when the layer has a bias (for outputs computed by a fused kernel).
    pub(crate) fn add_bias(&self, y: &Tensor) -> Result<Tensor> {
        Ok(match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y.clone(),
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        kernels::linear(x, &self.weight, self.bias.as_ref())
    }
}

/// PyTorch's default Linear init (kaiming uniform with a = sqrt(5)): U(-1/sqrt(in), 1/sqrt(in)).
pub(crate) fn linear_init(fan_in: usize) -> Init {
    let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// Layer norm over the last dim.
#[derive(Debug, Clone)]
pub(crate) struct Norm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl Norm {
    /// Standard `weight` / `bias` keys (both trainable).
    pub(crate) fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            eps: 1e-5,
        })
    }

    /// The planner's variant: trainable `gamma` and a fixed zero buffer `beta`.
    pub(crate) fn gamma_beta(dim: usize, vb: VarBuilder, buffers: &mut Buffers) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "gamma", Init::Const(1.0))?;
        let bias = buffers.get_or(&vb, "beta", &[dim], |dev| {
            Ok(Tensor::zeros(dim, DType::F32, dev)?)
        })?;
        Ok(Self {
            weight,
            bias,
            eps: 1e-5,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        kernels::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

/// Dropout that is the identity outside training or at p = 0.
pub(crate) fn dropout(x: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if !train || p <= 0.0 {
        return Ok(x.clone());
    }
    kernels::dropout(x, p)
}

/// Fixed tensors that are not trainable parameters (sin-cos tables, the planner's zero
/// LayerNorm bias). They are read from the weight file when it has them and computed otherwise;
/// the computed ones are kept here so that a freshly initialised model saves them too.
#[derive(Debug, Default, Clone)]
pub struct Buffers {
    computed: Vec<(String, Tensor)>,
}

impl Buffers {
    pub(crate) fn get_or(
        &mut self,
        vb: &VarBuilder,
        name: &str,
        shape: &[usize],
        compute: impl FnOnce(&Device) -> Result<Tensor>,
    ) -> Result<Tensor> {
        if vb.contains_tensor(name) {
            return Ok(vb.get(shape, name)?);
        }
        let t = compute(vb.device())?.to_dtype(vb.dtype())?;
        let key = if vb.prefix().is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", vb.prefix())
        };
        self.computed.push((key, t.clone()));
        Ok(t)
    }

    /// The computed buffers, with their full keys.
    pub fn computed(&self) -> &[(String, Tensor)] {
        &self.computed
    }
}

/// Planner feed-forward + multi-query attention layer (keys `layers.{i}.0.*` and `.1.*`).
#[derive(Debug, Clone)]
pub(crate) struct MqaLayer {
    attn_norm: Norm,
    to_q: Dense,
    to_kv: Dense,
    to_out: Dense,
    ff_norm: Norm,
    ff_in: Dense,
    ff_out: Dense,
    heads: usize,
    head_dim: usize,
    dropout: f32,
}

impl MqaLayer {
    pub(crate) fn new(
        width: usize,
        heads: usize,
        head_dim: usize,
        mlp_dim: usize,
        dropout: f32,
        vb: VarBuilder,
        buffers: &mut Buffers,
    ) -> Result<Self> {
        let a = vb.pp("0");
        let f = vb.pp("1");
        let attn_norm = Norm::gamma_beta(width, a.pp("norm"), buffers)?;
        let to_q = Dense::new(width, heads * head_dim, false, a.pp("to_q"))?;
        let to_kv = Dense::new(width, 2 * head_dim, false, a.pp("to_kv"))?;
        let to_out = Dense::new(heads * head_dim, width, false, a.pp("to_out").pp("0"))?;
        let ff_norm = Norm::gamma_beta(width, f.pp("norm"), buffers)?;
        let ff_in = Dense::new(width, mlp_dim, true, f.pp("net").pp("0"))?;
        let ff_out = Dense::new(mlp_dim, width, true, f.pp("net").pp("3"))?;
        Ok(Self {
            attn_norm,
            to_q,
            to_kv,
            to_out,
            ff_norm,
            ff_in,
            ff_out,
            heads,
            head_dim,
            dropout,
        })
    }

    /// x: (B, L, D).
    pub(crate) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let scale = (self.head_dim as f64).powf(-0.5);
        // Only the queries see the normalised stream; keys/values read the raw residual.
        let q = self.to_q.forward(&self.attn_norm.forward(x)?)?;
        let kv = self.to_kv.forward(x)?;
        // One shared key/value head: rows (l, h) of q attend the same L keys, so the kernel
        // reads q and kv as they are and writes (B, L, H * dh).
        let p = if train { self.dropout } else { 0.0 };
        let o = kernels::attention_shared_kv(&q, &kv, self.heads, scale, p)?;
        let o = dropout(&self.to_out.forward(&o)?, self.dropout, train)?;
        let x = (o + x)?;
        let h = kernels::gelu_erf(&self.ff_in.forward(&self.ff_norm.forward(&x)?)?)?;
        let h = dropout(&h, self.dropout, train)?;
        let h = dropout(&self.ff_out.forward(&h)?, self.dropout, train)?;
        Ok((h + x)?)
    }
}

/// Policy transformer layer (keys `layers.{i}.0.norm`, `.1.qkv`, `.1.output_layer.0`,
/// `.2.norm`, `.3.net.0`, `.3.net.3`): pre-norm, full multi-head attention with an optional
/// additive mask.
#[derive(Debug, Clone)]
pub(crate) struct VitLayer {
    attn_norm: Norm,
    qkv: Dense,
    out: Dense,
    ff_norm: Norm,
    ff_in: Dense,
    ff_out: Dense,
    heads: usize,
    head_dim: usize,
    dropout: f32,
    drop_path: f32,
}

/// Sizes of one [`VitLayer`] stack.
#[derive(Debug, Clone, Copy)]
pub(crate) struct VitDims {
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub mlp_dim: usize,
    pub dropout: f32,
    pub drop_path: f32,
}

impl VitLayer {
    pub(crate) fn new(d: VitDims, vb: VarBuilder) -> Result<Self> {
        let inner = d.heads * d.head_dim;
        let attn_norm = Norm::new(d.width, vb.pp("0").pp("norm"))?;
        let qkv = Dense::new(d.width, 3 * inner, false, vb.pp("1").pp("qkv"))?;
        let out = Dense::new(inner, d.width, true, vb.pp("1").pp("output_layer").pp("0"))?;
        let ff_norm = Norm::new(d.width, vb.pp("2").pp("norm"))?;
        let ff_in = Dense::new(d.width, d.mlp_dim, true, vb.pp("3").pp("net").pp("0"))?;
        let ff_out = Dense::new(d.mlp_dim, d.width, true, vb.pp("3").pp("net").pp("3"))?;
        Ok(Self {
            attn_norm,
            qkv,
            out,
            ff_norm,
            ff_in,
            ff_out,
            heads: d.heads,
            head_dim: d.head_dim,
            dropout: d.dropout,
            drop_path: d.drop_path,
        })
    }

    /// x: (B, L, D); mask: optional additive (L, L) mask (0 or -inf).
    pub(crate) fn forward(&self, x: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let scale = (self.head_dim as f64).powf(-0.5);
        let qkv = self.qkv.forward(&self.attn_norm.forward(x)?)?;
        // The kernel gathers the heads from qkv and writes them side by side (B, L, H * dh).
        let p = if train { self.dropout } else { 0.0 };
        let o = kernels::attention_packed(&qkv, self.heads, mask, scale, p)?;
        let o = dropout(&self.out.forward(&o)?, self.dropout, train)?;
        let x = (o + x)?;
        let f = kernels::gelu_erf(&self.ff_in.forward(&self.ff_norm.forward(&x)?)?)?;
        let f = dropout(&f, self.dropout, train)?;
        let f = dropout(&self.ff_out.forward(&f)?, self.dropout, train)?;
        let f = drop_path(&f, self.drop_path, train)?;
        Ok((f + x)?)
    }
}

/// Stochastic depth: drops the whole branch per sample with probability p, rescaling the rest.
fn drop_path(x: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if !train || p <= 0.0 {
        return Ok(x.clone());
    }
    let b = x.dim(0)?;
    let mut shape = vec![1usize; x.rank()];
    shape[0] = b;
    let keep = Tensor::rand(0f32, 1f32, b, x.device())?
        .ge(f64::from(p))?
        .to_dtype(x.dtype())?
        .reshape(shape)?;
    Ok((x.broadcast_mul(&keep)? / (1.0 - f64::from(p)))?)
}

/// A stack of [`VitLayer`]s under `layers.{i}`.
#[derive(Debug, Clone)]
pub(crate) struct VitStack {
    layers: Vec<VitLayer>,
}

impl VitStack {
    pub(crate) fn new(d: VitDims, vb: VarBuilder) -> Result<Self> {
        let layers = (0..d.depth)
            .map(|i| VitLayer::new(d, vb.pp("layers").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    pub(crate) fn forward(&self, x: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let mut x = x.clone();
        for layer in &self.layers {
            x = layer.forward(&x, mask, train)?;
        }
        Ok(x)
    }
}

/// 1-D sin-cos table (len, dim): concat(sin(pos w), cos(pos w)), w_i = base^(-i / (dim/2)).
pub(crate) fn sincos_1d(positions: &[f32], dim: usize, base: f64) -> Vec<f32> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(positions.len() * dim);
    for &p in positions {
        let row_start = out.len();
        out.resize(row_start + dim, 0.0);
        for i in 0..half {
            let w = 1.0 / base.powf(i as f64 / half as f64);
            let a = f64::from(p) * w;
            out[row_start + i] = a.sin() as f32;
            out[row_start + half + i] = a.cos() as f32;
        }
    }
    out
}

/// 2-D sin-cos table (side*side, dim), row-major patches: the first dim/2 channels encode the
/// column index, the last dim/2 the row index (base 10000).
pub(crate) fn sincos_2d(side: usize, dim: usize, dev: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(side * side * dim);
    for row in 0..side {
        for col in 0..side {
            out.extend(sincos_1d(&[col as f32], half, 10000.0));
            out.extend(sincos_1d(&[row as f32], half, 10000.0));
        }
    }
    Ok(Tensor::from_vec(out, (1, side * side, dim), dev)?)
}

/// Block-causal additive mask (steps * per_step)^2: a token of step i sees all tokens of steps <= i.
pub(crate) fn block_causal_mask(steps: usize, per_step: usize, dev: &Device) -> Result<Tensor> {
    let l = steps * per_step;
    let mut m = vec![0f32; l * l];
    for i in 0..l {
        for j in 0..l {
            if j / per_step > i / per_step {
                m[i * l + j] = f32::NEG_INFINITY;
            }
        }
    }
    Ok(Tensor::from_vec(m, (l, l), dev)?)
}

/// A BatchNorm over the channels of channels-last activations (..., C), under PyTorch's keys
/// (`weight`, `bias`, `running_mean`, `running_var`). Training normalises with the batch
/// statistics through one fused kernel ([`kernels::batch_norm_rows`]) and updates the running
/// statistics as torch.nn.BatchNorm2d does (momentum 0.1, unbiased running variance).
#[derive(Debug, Clone)]
pub(crate) struct ChannelNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
}

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

impl ChannelNorm {
    pub(crate) fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let running_mean = vb.get_with_hints(channels, "running_mean", Init::Const(0.))?;
        let running_var = vb.get_with_hints(channels, "running_var", Init::Const(1.))?;
        Ok(Self {
            weight: vb.get_with_hints(channels, "weight", Init::Const(1.))?,
            bias: vb.get_with_hints(channels, "bias", Init::Const(0.))?,
            // Shares the storage of a trainable VarMap's tensor (so the update is saved).
            running_mean: Var::from_tensor(&running_mean)?,
            running_var: Var::from_tensor(&running_var)?,
        })
    }

    /// Training mode: batch statistics over every row, then ReLU when `relu`.
    pub(crate) fn forward_train(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let moments = kernels::column_moments(x)?;
        let rows = (x.elem_count() / x.dims().last().copied().unwrap_or(1).max(1)) as f64;
        let (mean, var) = (moments.get(0)?, moments.get(1)?);
        let keep = 1.0 - BN_MOMENTUM;
        let unbiased = BN_MOMENTUM * rows / (rows - 1.0).max(1.0);
        if crate::shard::updates_running_stats() {
            self.running_mean
                .set(&((self.running_mean.as_tensor() * keep)? + (mean * BN_MOMENTUM)?)?)?;
            self.running_var
                .set(&((self.running_var.as_tensor() * keep)? + (var * unbiased)?)?)?;
        }
        kernels::batch_norm_rows(x, &self.weight, &self.bias, BN_EPS, relu)
    }

    /// Eval mode as y = x * scale + shift (running statistics).
    pub(crate) fn affine(&self) -> Result<(Tensor, Tensor)> {
        let inv = (self.running_var.as_tensor() + BN_EPS)?.sqrt()?.recip()?;
        let scale = (&self.weight * &inv)?;
        let shift = (&self.bias - (self.running_mean.as_tensor() * &scale)?)?;
        Ok((scale, shift))
    }

    /// Eval mode on (..., C) rows: the running statistics.
    pub(crate) fn forward_eval(&self, x: &Tensor) -> Result<Tensor> {
        let (scale, shift) = self.affine()?;
        Ok(x.broadcast_mul(&scale)?.broadcast_add(&shift)?)
    }
}
