//! The backbone's convolutions for inference: the 3x3 stride-1 ones by Winograd's F(2x2, 3x3)
//! (`winograd`), the others by im2col into a (C*k*k, OH*OW) matrix filled in
//! parallel (one row per tap, contiguous writes), one multi-threaded GEMM per image straight
//! into the NCHW output, and the bias, residual and ReLU in one pass after it. candle's own
//! conv2d spent 41 % of an ACT forward pass at 480x640 in its single-threaded unfold
//! (perf, docs/performance.md); this is the same arithmetic.

use candle_core::{Device, Storage, Tensor};
use rayon::prelude::*;

use super::winograd::Winograd;
use crate::error::{ModelError, Result};

thread_local! {
    static COLS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The Winograd path's transformed input and product, reused likewise.
    static WINOGRAD: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// A k x k convolution with a bias (the folded frozen batch norm).
#[derive(Debug, Clone)]
pub(crate) struct Conv {
    /// (out, in * k * k), row-major.
    weight: Vec<f32>,
    bias: Vec<f32>,
    out_c: usize,
    in_c: usize,
    k: usize,
    stride: usize,
    pad: usize,
    /// The Winograd form, for the 3x3 / stride 1 / padding 1 convolutions.
    winograd: Option<Winograd>,
}

/// Runs `f` on the f32 contents of a contiguous CPU tensor.
fn with_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return Err(ModelError::InvalidConfig {
            reason: "the ACT backbone runs on the CPU".into(),
        });
    };
    let all = cpu.as_slice::<f32>()?;
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| ModelError::InvalidConfig {
            reason: "non-contiguous backbone input".into(),
        })?;
    f(&all[start..end])
}

fn out_side(n: usize, k: usize, stride: usize, pad: usize) -> usize {
    (n + 2 * pad).saturating_sub(k) / stride + 1
}

/// dst (m x n, row stride n) = a (m x k, row-major) * b (k x n, row-major), on all threads.
fn gemm_rows(dst: &mut [f32], a: &[f32], b: &[f32], (m, k, n): (usize, usize, usize)) {
    gemm_strided(dst, n, a, k, b, n, (m, k, n));
}

/// dst (m x n, row stride `dst_rs`) = a (m x k, row stride `a_rs`) * b (k x n, row stride
/// `b_rs`), columns contiguous, on all of rayon's threads.
pub(crate) fn gemm_strided(
    dst: &mut [f32],
    dst_rs: usize,
    a: &[f32],
    a_rs: usize,
    b: &[f32],
    b_rs: usize,
    (m, k, n): (usize, usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    let fits = |len: usize, rows: usize, rs: usize, cols: usize| {
        rs >= cols && (rows - 1) * rs + cols <= len
    };
    assert!(
        fits(dst.len(), m, dst_rs, n)
            && (k == 0 || (fits(a.len(), m, a_rs, k) && fits(b.len(), k, b_rs, n))),
        "conv gemm: ({m}x{k}) x ({k}x{n}) does not fit its buffers"
    );
    if k == 0 {
        for r in 0..m {
            dst[r * dst_rs..r * dst_rs + n].fill(0.0);
        }
        return;
    }
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    let s = |v: usize| v as isize;
    // SAFETY: every element the strides address lies inside its slice (checked above: the
    // last row starts at (rows - 1) * stride and has `cols` contiguous elements); dst is a
    // distinct &mut slice, so it aliases neither input; read_dst is false, so its prior
    // contents are not read.
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            s(dst_rs),
            false,
            a.as_ptr(),
            1,
            s(a_rs),
            b.as_ptr(),
            1,
            s(b_rs),
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        );
    }
}

impl Conv {
    /// From a (out, in, k, k) weight tensor and an (out) bias.
    pub(crate) fn new(weight: &Tensor, bias: &Tensor, stride: usize, pad: usize) -> Result<Self> {
        let (out_c, in_c, k, k2) = weight.dims4()?;
        if k != k2 || stride == 0 {
            return Err(ModelError::InvalidConfig {
                reason: format!("backbone conv {:?} stride {stride}", weight.dims()),
            });
        }
        let weight: Vec<f32> = weight.flatten_all()?.to_vec1()?;
        let winograd =
            (k == 3 && stride == 1 && pad == 1).then(|| Winograd::new(&weight, out_c, in_c));
        Ok(Self {
            weight,
            bias: bias.flatten_all()?.to_vec1()?,
            out_c,
            in_c,
            k,
            stride,
            pad,
            winograd,
        })
    }

    /// Fills `cols` (C*k*k rows of OH*OW) for one image (C, H, W).
    fn unfold(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        (oh, ow): (usize, usize),
        cols: &mut [f32],
    ) {
        let (k, s, p) = (self.k, self.stride, self.pad);
        cols.par_chunks_mut(oh * ow)
            .enumerate()
            .for_each(|(r, row)| {
                let (c, ki, kj) = (r / (k * k), (r / k) % k, r % k);
                let plane = &x[c * h * w..(c + 1) * h * w];
                // Output columns j whose input column j*s + kj - p lies inside the image.
                let j0 = p.saturating_sub(kj).div_ceil(s).min(ow);
                let j1 = if w + p > kj {
                    (w + p - kj).div_ceil(s).min(ow)
                } else {
                    0
                }
                .max(j0);
                for (o, out) in row.chunks_exact_mut(ow).enumerate() {
                    let ih = (o * s + ki) as isize - p as isize;
                    if ih < 0 || ih as usize >= h {
                        out.fill(0.0);
                        continue;
                    }
                    let line = &plane[ih as usize * w..(ih as usize + 1) * w];
                    out[..j0].fill(0.0);
                    out[j1..].fill(0.0);
                    if j1 > j0 {
                        let first = j0 * s + kj - p;
                        if s == 1 {
                            out[j0..j1].copy_from_slice(&line[first..first + (j1 - j0)]);
                        } else {
                            for (v, x) in
                                out[j0..j1].iter_mut().zip(line[first..].iter().step_by(s))
                            {
                                *v = *x;
                            }
                        }
                    }
                }
            });
    }

    /// y = conv(x) + bias (+ residual), then ReLU when `relu`; x (B, C, H, W).
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        let dims = x.dims4()?;
        with_slice(x, |xs| self.forward_slice(xs, dims, residual, relu))
    }

    /// [`Conv::forward`] on the f32 values of a (B, C, H, W) input held by the caller (the
    /// backbone's normalised images, written once into a buffer reused from step to step).
    pub(crate) fn forward_slice(
        &self,
        xs: &[f32],
        (b, c, h, w): (usize, usize, usize, usize),
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        if c != self.in_c || xs.len() != b * c * h * w {
            return Err(ModelError::InvalidConfig {
                reason: format!(
                    "backbone conv takes {} channels, got {c} ({} values for {b}x{c}x{h}x{w})",
                    self.in_c,
                    xs.len()
                ),
            });
        }
        let (oh, ow) = (
            out_side(h, self.k, self.stride, self.pad),
            out_side(w, self.k, self.stride, self.pad),
        );
        let (p, kk, m) = (oh * ow, c * self.k * self.k, self.out_c);
        let mut out = vec![0f32; b * m * p];
        let direct = self.k == 1 && self.stride == 1 && self.pad == 0;
        {
            // The unfolded matrix is reused from call to call (up to 44 MB per image at
            // 480x640: fresh pages cost 12 % of a forward pass in clearing).
            COLS.with(|cell| {
                let mut cols = cell.borrow_mut();
                let need = if direct || self.winograd.is_some() {
                    0
                } else {
                    kk * p
                };
                if cols.len() < need {
                    cols.resize(need, 0.0);
                }
                let cols = &mut cols[..need];
                for i in 0..b {
                    let img = &xs[i * c * h * w..(i + 1) * c * h * w];
                    let dst = &mut out[i * m * p..(i + 1) * m * p];
                    if let Some(wino) = &self.winograd {
                        WINOGRAD.with(|cell| {
                            let (v, mm) = &mut *cell.borrow_mut();
                            wino.forward_image(img, (h, w), dst, v, mm);
                        });
                    } else if direct {
                        gemm_rows(dst, &self.weight, img, (m, kk, p));
                    } else {
                        self.unfold(img, (h, w), (oh, ow), cols);
                        gemm_rows(dst, &self.weight, cols, (m, kk, p));
                    }
                }
            });
        }
        let finish = |res: Option<&[f32]>, out: &mut Vec<f32>| {
            out.par_chunks_mut(p).enumerate().for_each(|(row, vals)| {
                let bias = self.bias[row % m];
                let r = res.map(|r| &r[row * p..(row + 1) * p]);
                for (j, v) in vals.iter_mut().enumerate() {
                    let mut y = *v + bias;
                    if let Some(r) = r {
                        y += r[j];
                    }
                    *v = if relu { y.max(0.0) } else { y };
                }
            });
        };
        match residual {
            Some(r) => {
                if r.dims() != [b, m, oh, ow] {
                    return Err(ModelError::InvalidConfig {
                        reason: format!("residual {:?} for output {:?}", r.dims(), [b, m, oh, ow]),
                    });
                }
                with_slice(r, |rs| {
                    finish(Some(rs), &mut out);
                    Ok(())
                })?;
            }
            None => finish(None, &mut out),
        }
        Ok(Tensor::from_vec(out, (b, m, oh, ow), &Device::Cpu)?)
    }
}

/// Max pool 3x3, stride 2, padding 1 (torch's -inf padding), over (B, C, H, W).
pub(crate) fn max_pool_3s2p1(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = (out_side(h, 3, 2, 1), out_side(w, 3, 2, 1));
    let mut out = vec![0f32; b * c * oh * ow];
    with_slice(x, |xs| {
        out.par_chunks_mut(oh * ow)
            .enumerate()
            .for_each(|(plane_i, dst)| {
                let plane = &xs[plane_i * h * w..(plane_i + 1) * h * w];
                for i in 0..oh {
                    let rows = (2 * i).saturating_sub(1)..(2 * i + 2).min(h);
                    for j in 0..ow {
                        let cols = (2 * j).saturating_sub(1)..(2 * j + 2).min(w);
                        let mut m = f32::NEG_INFINITY;
                        for r in rows.clone() {
                            for v in &plane[r * w + cols.start..r * w + cols.end] {
                                m = m.max(*v);
                            }
                        }
                        dst[i * ow + j] = m;
                    }
                }
            });
        Ok(())
    })?;
    Ok(Tensor::from_vec(out, (b, c, oh, ow), &Device::Cpu)?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn seq(shape: &[usize], seed: f32) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i as f32 * 0.618 + seed).fract() - 0.5) * 2.0)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn conv_matches_candle_for_every_backbone_shape() {
        for (c, o, k, s, p, h, w) in [
            (3, 8, 7, 2, 3, 19, 23),
            (4, 6, 3, 1, 1, 9, 7),
            (32, 8, 3, 1, 1, 12, 10),
            (3, 5, 3, 1, 1, 1, 2),
            (4, 6, 3, 2, 1, 9, 8),
            (5, 3, 1, 2, 0, 7, 9),
            (5, 3, 1, 1, 0, 4, 4),
        ] {
            let x = seq(&[2, c, h, w], 0.1);
            let wt = seq(&[o, c, k, k], 0.3);
            let bias = seq(&[o], 0.7);
            let conv = Conv::new(&wt, &bias, s, p).unwrap();
            let want = x
                .conv2d(&wt, p, s, 1, 1)
                .unwrap()
                .broadcast_add(&bias.reshape((1, o, 1, 1)).unwrap())
                .unwrap();
            let res = seq(want.dims(), 0.9);
            let want_res = (&want + &res).unwrap().relu().unwrap();
            for (got, want) in [
                (conv.forward(&x, None, false).unwrap(), want.clone()),
                (conv.forward(&x, Some(&res), true).unwrap(), want_res),
            ] {
                assert_eq!(got.dims(), want.dims());
                let d = max_abs_diff(&got, &want);
                assert!(d < 1e-5, "c{c} o{o} k{k} s{s} p{p}: {d}");
            }
        }
    }

    #[test]
    fn max_pool_pads_with_minus_infinity() {
        let x = (seq(&[1, 2, 7, 6], 0.2) - 5.0).unwrap(); // all negative
        let want = x
            .pad_with_same(2, 1, 1)
            .unwrap()
            .pad_with_same(3, 1, 1)
            .unwrap()
            .max_pool2d_with_stride((3, 3), (2, 2))
            .unwrap();
        let got = max_pool_3s2p1(&x).unwrap();
        assert_eq!(got.dims(), want.dims());
        let d = max_abs_diff(&got, &want);
        assert_eq!(d, 0.0);
    }
}
