//! The policy's per-view image encoder (`image_encoders.{v}`): Conv2d k7 s2 p3 (no bias) ->
//! BatchNorm -> ReLU -> Conv2d k8 s8 (bias) -> BatchNorm, giving (H/16)^2 tokens per view.
//!
//! Both convs run as GEMMs over unfolded patches in channels-last layout (candle's generic
//! conv2d is several times slower here), and at inference the BatchNorms are folded into the
//! conv weights once (running statistics). The first conv is one fused kernel
//! (`kernels::conv_k7s2p3`: each frame unfolded into a scratch buffer, weight gradient only,
//! as the frames need none).

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::error::Result;
use crate::kernels;
use crate::nn::{linear_init, ChannelNorm, Dense};

#[derive(Debug, Clone)]
struct Folded {
    conv0: Dense,
    proj: Dense,
}

/// One view's image encoder.
#[derive(Debug, Clone)]
pub(crate) struct PatchEncoder {
    /// Conv k7 weight as (mid, 3*7*7).
    conv0: Dense,
    bn0: ChannelNorm,
    proj_w: Tensor,
    proj_b: Tensor,
    bn1: ChannelNorm,
    out_channels: usize,
    folded: Option<Folded>,
}

const K0: usize = 7;
const K1: usize = 8;

impl PatchEncoder {
    pub(crate) fn new(mid: usize, out: usize, vb: VarBuilder) -> Result<Self> {
        let w0 = vb.pp("conv").pp("0").get_with_hints(
            (mid, 3, K0, K0),
            "weight",
            linear_init(3 * K0 * K0),
        )?;
        let conv0 = Dense::from_parts(w0.reshape((mid, 3 * K0 * K0))?, None);
        let bn0 = ChannelNorm::new(mid, vb.pp("conv").pp("1"))?;
        let pvb = vb.pp("proj");
        let proj_w =
            pvb.get_with_hints((out, mid, K1, K1), "weight", linear_init(mid * K1 * K1))?;
        let proj_b = pvb.get_with_hints(out, "bias", linear_init(mid * K1 * K1))?;
        let bn1 = ChannelNorm::new(out, vb.pp("bn"))?;
        let mut enc = Self {
            conv0,
            bn0,
            proj_w,
            proj_b,
            bn1,
            out_channels: out,
            folded: None,
        };
        if !enc.proj_w.is_variable() {
            enc.folded = Some(enc.fold()?);
        }
        Ok(enc)
    }

    /// Folds both BatchNorms (running stats) into the conv weights.
    fn fold(&self) -> Result<Folded> {
        let (s0, b0) = self.bn0.affine()?;
        let w0 = self.conv0.weight().broadcast_mul(&s0.unsqueeze(1)?)?;
        let conv0 = Dense::from_parts(w0, Some(b0));
        let (scale, shift) = self.bn1.affine()?;
        let c = self.out_channels;
        let w = self
            .proj_w
            .broadcast_mul(&scale.reshape((c, 1, 1, 1))?)?
            .reshape((c, ()))?;
        let b = ((&self.proj_b * &scale)? + shift)?;
        Ok(Folded {
            conv0,
            proj: Dense::from_parts(w, Some(b)),
        })
    }

    /// images (B, 3, H, W) in 0..255 -> tokens (B, (H/16)^2, C).
    pub(crate) fn forward(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let (_, _, h, _) = images.dims4()?;
        let side = h / 2;
        // The k7 s2 conv on the raw frames (scaled to [0, 1]), channels-last, no bias.
        let conv0 = |d: &Dense| kernels::conv_k7s2p3(images, d.weight(), 1.0 / 255.0);
        if !train {
            let run = |f: &Folded| -> Result<Tensor> {
                let x = f.conv0.add_bias(&conv0(&f.conv0)?)?.relu()?;
                f.proj.forward(&unfold_channels_last(&x, side)?)
            };
            return match &self.folded {
                Some(f) => run(f),
                None => run(&self.fold()?),
            };
        }
        // Training: batch statistics, channels-last throughout.
        let x = self.bn0.forward_train(&conv0(&self.conv0)?, true)?;
        let c = self.out_channels;
        let w = self.proj_w.reshape((c, ()))?;
        let proj = Dense::from_parts(w, Some(self.proj_b.clone()));
        let t = proj.forward(&unfold_channels_last(&x, side)?)?;
        self.bn1.forward_train(&t, false)
    }
}

/// Channels-last (B, side*side, C) -> (B, (side/8)^2, C*8*8): the k8 s8 patches, patches
/// row-major, channel-major inside a patch (the Conv2d weight layout).
fn unfold_channels_last(x: &Tensor, side: usize) -> Result<Tensor> {
    let (b, _, c) = x.dims3()?;
    let s = side / K1;
    Ok(x.reshape((b, s, K1, s, K1, c))?
        .permute((0, 1, 3, 5, 2, 4))?
        .contiguous()?
        .reshape((b, s * s, c * K1 * K1))?)
}
