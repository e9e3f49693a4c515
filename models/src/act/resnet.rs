//! torchvision's ResNet-18/34 up to `layer4`, with LeRobot's frozen batch norms folded into
//! the convolutions at load time (y = conv(x, w * s) + (b - mean * s), s = weight / sqrt(var +
//! eps)): inference-only, one convolution and one add per norm.

use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};

use super::conv::{max_pool_3s2p1, Conv};
use crate::error::Result;

/// torchvision's `FrozenBatchNorm2d` eps.
const BN_EPS: f64 = 1e-5;

/// A convolution with its frozen batch norm folded in.
#[derive(Debug, Clone)]
struct ConvBn {
    conv: Conv,
}

impl ConvBn {
    /// `conv` (no bias) of shape (out, in, k, k) under `vb_conv`, norm under `vb_bn`.
    fn new(
        vb_conv: VarBuilder,
        vb_bn: VarBuilder,
        (out, inp, k): (usize, usize, usize),
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let w = vb_conv.get_with_hints(
            (out, inp, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let gamma = vb_bn.get_with_hints(out, "weight", Init::Const(1.0))?;
        let beta = vb_bn.get_with_hints(out, "bias", Init::Const(0.0))?;
        let mean = vb_bn.get_with_hints(out, "running_mean", Init::Const(0.0))?;
        let var = vb_bn.get_with_hints(out, "running_var", Init::Const(1.0))?;
        let scale = (gamma * (var + BN_EPS)?.sqrt()?.recip()?)?;
        let weight = w.broadcast_mul(&scale.reshape((out, 1, 1, 1))?)?;
        let bias = (beta - (mean * &scale)?)?;
        Ok(Self {
            conv: Conv::new(&weight, &bias, stride, padding)?,
        })
    }

    /// conv + bias (+ residual), ReLU when `relu`.
    fn forward(&self, x: &Tensor, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
        self.conv.forward(x, residual, relu)
    }
}

/// torchvision's `BasicBlock`.
#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
}

impl BasicBlock {
    fn new(vb: VarBuilder, inp: usize, out: usize, stride: usize) -> Result<Self> {
        let conv1 = ConvBn::new(vb.pp("conv1"), vb.pp("bn1"), (out, inp, 3), stride, 1)?;
        let conv2 = ConvBn::new(vb.pp("conv2"), vb.pp("bn2"), (out, out, 3), 1, 1)?;
        let downsample = if stride != 1 || inp != out {
            let d = vb.pp("downsample");
            Some(ConvBn::new(d.pp("0"), d.pp("1"), (out, inp, 1), stride, 0)?)
        } else {
            None
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv1.forward(x, None, true)?;
        let skip = match &self.downsample {
            Some(d) => d.forward(x, None, false)?,
            None => x.clone(),
        };
        self.conv2.forward(&y, Some(&skip), true)
    }
}

/// The backbone: (B, 3, H, W) normalised images -> (B, 512, ceil(H/32), ceil(W/32)).
#[derive(Debug, Clone)]
pub struct ResNet {
    stem: ConvBn,
    stages: Vec<Vec<BasicBlock>>,
}

/// Channels after the backbone.
pub const FEATURE_CHANNELS: usize = 512;

impl ResNet {
    /// Loads torchvision's keys (`conv1`, `bn1`, `layerN.M.*`) under `vb`.
    pub fn new(vb: VarBuilder, blocks: [usize; 4]) -> Result<Self> {
        let stem = ConvBn::new(vb.pp("conv1"), vb.pp("bn1"), (64, 3, 7), 2, 3)?;
        let mut stages = Vec::new();
        let mut inp = 64;
        for (i, &n) in blocks.iter().enumerate() {
            let out = 64 << i;
            let vb_stage = vb.pp(format!("layer{}", i + 1));
            let mut stage = Vec::new();
            for j in 0..n {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                stage.push(BasicBlock::new(
                    vb_stage.pp(j.to_string()),
                    inp,
                    out,
                    stride,
                )?);
                inp = out;
            }
            stages.push(stage);
        }
        Ok(Self { stem, stages })
    }

    /// The feature map of `layer4` for images held by the caller as (B, 3, H, W) f32 values:
    /// the stem reads them in place (no tensor copy of the input).
    pub fn forward_slice(&self, x: &[f32], dims: (usize, usize, usize, usize)) -> Result<Tensor> {
        let y = self.stem.conv.forward_slice(x, dims, None, true)?;
        let mut y = max_pool_3s2p1(&y)?;
        for stage in &self.stages {
            for block in stage {
                y = block.forward(&y)?;
            }
        }
        Ok(y)
    }
}

/// A 1x1 convolution as a matmul over channels: (B, C, H, W) -> (B, H*W, D) tokens.
#[derive(Debug, Clone)]
pub struct PointwiseProjection {
    weight: Tensor,
    bias: Tensor,
}

impl PointwiseProjection {
    /// `weight` (D, C, 1, 1) and `bias` (D) under `vb`.
    pub fn new(vb: VarBuilder, channels: usize, dim: usize) -> Result<Self> {
        let weight = vb
            .get_with_hints(
                (dim, channels, 1, 1),
                "weight",
                crate::nn::linear_init(channels),
            )?
            .reshape((dim, channels))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    /// Tokens in row-major (h, w) order, as LeRobot's `(h w) b c` rearrange.
    pub fn tokens(&self, features: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = features.dims4()?;
        let x = features
            .reshape((b, c, h * w))?
            .transpose(1, 2)?
            .contiguous()?;
        let y = candle_nn::Linear::new(self.weight.clone(), Some(self.bias.clone())).forward(&x)?;
        Ok(y)
    }
}
