//! The policy's per-view image encoder (`image_encoders.{v}`): Conv2d k7 s2 p3 (no bias) ->
//! BatchNorm -> ReLU -> Conv2d k8 s8 (bias) -> BatchNorm, giving (H/16)^2 tokens per view.
//!
//! At inference the BatchNorms are folded into the convs once (running statistics), and the
//! k8 s8 conv runs as one GEMM over unfolded patches, producing (B, P, C) tokens directly.

use candle_core::{Module, ModuleT, Tensor};
use candle_nn::{batch_norm, BatchNorm, Conv2d, Conv2dConfig, VarBuilder};

use crate::error::Result;
use crate::nn::{linear_init, Dense};

#[derive(Debug, Clone)]
struct Folded {
    conv0: Conv2d,
    proj: Dense,
}

/// One view's image encoder.
#[derive(Debug, Clone)]
pub(crate) struct PatchEncoder {
    conv0: Conv2d,
    bn0: BatchNorm,
    proj_w: Tensor,
    proj_b: Tensor,
    bn1: BatchNorm,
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
        let conv0 = Conv2d::new(
            w0,
            None,
            Conv2dConfig {
                padding: 3,
                stride: 2,
                ..Default::default()
            },
        );
        let bn0 = batch_norm(mid, 1e-5, vb.pp("conv").pp("1"))?;
        let pvb = vb.pp("proj");
        let proj_w =
            pvb.get_with_hints((out, mid, K1, K1), "weight", linear_init(mid * K1 * K1))?;
        let proj_b = pvb.get_with_hints(out, "bias", linear_init(mid * K1 * K1))?;
        let bn1 = batch_norm(out, 1e-5, vb.pp("bn"))?;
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
        let conv0 = self.conv0.absorb_bn(&self.bn0)?;
        let (scale, shift) = bn_affine(&self.bn1)?;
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
        let x = (images / 255.0)?;
        if !train {
            if let Some(f) = &self.folded {
                let h = f.conv0.forward(&x)?.relu()?;
                return f.proj.forward(&unfold(&h)?);
            }
            let f = self.fold()?;
            let h = f.conv0.forward(&x)?.relu()?;
            return f.proj.forward(&unfold(&h)?);
        }
        let h = self.conv0.forward(&x)?;
        let h = self.bn0.forward_t(&h, true)?.relu()?;
        let c = self.out_channels;
        let w = self.proj_w.reshape((c, ()))?;
        let t = Dense::from_parts(w, Some(self.proj_b.clone())).forward(&unfold(&h)?)?;
        // BatchNorm wants channels at dim 1.
        let t = self
            .bn1
            .forward_t(&t.transpose(1, 2)?.contiguous()?, true)?;
        Ok(t.transpose(1, 2)?.contiguous()?)
    }
}

/// (B, C, H, W) -> (B, (H/8)*(W/8), C*8*8), patches row-major, channel-major inside a patch.
fn unfold(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (sh, sw) = (h / K1, w / K1);
    Ok(x.reshape((b, c, sh, K1, sw, K1))?
        .permute((0, 2, 4, 1, 3, 5))?
        .contiguous()?
        .reshape((b, sh * sw, c * K1 * K1))?)
}

/// Eval-mode BatchNorm as y = x * scale + shift.
fn bn_affine(bn: &BatchNorm) -> Result<(Tensor, Tensor)> {
    let inv = (bn.running_var() + bn.eps())?.sqrt()?.recip()?;
    let (scale, shift) = match bn.weight_and_bias() {
        Some((w, b)) => {
            let scale = (w * &inv)?;
            let shift = (b - (bn.running_mean() * &scale)?)?;
            (scale, shift)
        }
        None => {
            let shift = (bn.running_mean() * &inv)?.neg()?;
            (inv, shift)
        }
    };
    Ok((scale, shift))
}
