//! Fused CPU kernels with analytic backward passes: layer norm, softmax over the last dim and
//! exact (erf) GELU, as candle `CustomOp`s.
//!
//! candle 0.11's fused layer norm and softmax have no backward pass, so a training graph had to
//! use composed versions (a dozen element-wise ops, each a serial loop with its own buffer and
//! its own backward). These kernels make one pass over the rows (parallel over rows with
//! rayon), and their backward is one more pass computed from the saved input or output. The
//! networks use them in training and inference alike. f32 and f64 (the finite-difference tests
//! run in f64); inputs may be strided (they are gathered once).

use std::borrow::Cow;

use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor,
    WithDType,
};
use num_traits::Float;
use rayon::prelude::*;

use crate::error::Result;

/// Rows per parallel task: below this a row loop is cheaper than the thread hand-off.
const MIN_ELEMS_PER_TASK: usize = 16 * 1024;

/// Element types the kernels run on.
trait Elem: WithDType + Float + std::ops::AddAssign + std::ops::MulAssign + Send + Sync {
    fn erf(self) -> Self;
}

impl Elem for f32 {
    fn erf(self) -> Self {
        candle_core::cpu::erf::erf_f32(self)
    }
}

impl Elem for f64 {
    fn erf(self) -> Self {
        candle_core::cpu::erf::erf_f64(self)
    }
}

/// The tensor's values in row-major order: borrowed when contiguous, gathered otherwise.
fn values<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<Cow<'a, [T]>> {
    let data = s.as_slice::<T>()?;
    if let Some((a, b)) = l.contiguous_offsets() {
        return Ok(Cow::Borrowed(&data[a..b]));
    }
    let dims = l.dims();
    let stride = l.stride();
    let n = l.shape().elem_count();
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; dims.len()];
    for _ in 0..n {
        let off = l.start_offset() + idx.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>();
        out.push(data[off]);
        for d in (0..dims.len()).rev() {
            idx[d] += 1;
            if idx[d] < dims[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(Cow::Owned(out))
}

/// Last-dim size and row count of a layout.
fn rows_of(l: &Layout) -> candle_core::Result<(usize, usize)> {
    let d = l.dims().last().copied().unwrap_or(1);
    if d == 0 {
        candle_core::bail!("kernels: last dimension is empty");
    }
    Ok((l.shape().elem_count() / d, d))
}

/// Rows per rayon task for rows of `d` values.
fn rows_per_task(d: usize) -> usize {
    (MIN_ELEMS_PER_TASK / d.max(1)).max(1)
}

/// Calls `$f::<T>` with the storage's element type (f32 or f64), wrapping the Vec it returns.
macro_rules! dispatch {
    ($name:expr, $s:expr, $f:ident ( $($arg:expr),* )) => {{
        let out: candle_core::Result<CpuStorage> = match $s {
            CpuStorage::F32(_) => Ok(CpuStorage::F32($f::<f32>($($arg),*)?)),
            CpuStorage::F64(_) => Ok(CpuStorage::F64($f::<f64>($($arg),*)?)),
            other => Err(candle_core::Error::Msg(format!(
                "{}: unsupported dtype {:?}",
                $name,
                other.dtype()
            ))),
        };
        out
    }};
}

// ---------------------------------------------------------------------------------------------
// Layer norm over the last dim: y = (x - mean) / sqrt(var + eps) * w + b.

struct LayerNorm {
    eps: f64,
}

/// (mean, 1 / sqrt(var + eps)) of one row.
fn moments<T: Elem>(row: &[T], eps: f64) -> (T, T) {
    let n = T::from(row.len()).unwrap_or_else(T::one);
    let mean = row.iter().fold(T::zero(), |a, &v| a + v) / n;
    let var = row
        .iter()
        .fold(T::zero(), |a, &v| a + (v - mean) * (v - mean))
        / n;
    let eps = T::from(eps).unwrap_or_else(T::zero);
    (mean, (var + eps).sqrt().recip())
}

fn layer_norm_fwd<T: Elem>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    s3: &CpuStorage,
    l3: &Layout,
    eps: f64,
) -> candle_core::Result<Vec<T>> {
    let (_, d) = rows_of(l1)?;
    let (x, w, b) = (
        values::<T>(s1, l1)?,
        values::<T>(s2, l2)?,
        values::<T>(s3, l3)?,
    );
    if w.len() != d || b.len() != d {
        candle_core::bail!(
            "layer_norm: weight/bias of {}/{} for rows of {d}",
            w.len(),
            b.len()
        );
    }
    let mut out = vec![T::zero(); x.len()];
    let per = rows_per_task(d) * d;
    out.par_chunks_mut(per)
        .zip(x.par_chunks(per))
        .for_each(|(o, xs)| {
            for (orow, xrow) in o.chunks_exact_mut(d).zip(xs.chunks_exact(d)) {
                let (mean, rstd) = moments(xrow, eps);
                for (((y, &v), &wi), &bi) in orow.iter_mut().zip(xrow).zip(w.iter()).zip(b.iter()) {
                    *y = (v - mean) * rstd * wi + bi;
                }
            }
        });
    Ok(out)
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "samtm-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let out = dispatch!(
            self.name(),
            s1,
            layer_norm_fwd(s1, l1, s2, l2, s3, l3, self.eps)
        )?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = x.dims().last().copied().unwrap_or(1);
        let rows = x.elem_count() / d.max(1);
        // One pass: dx in the first `rows` rows, then dw, then db.
        let packed = x.apply_op3_no_bwd(w, grad, &LayerNormGrad { eps: self.eps })?;
        let dx = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
        let dw = packed.narrow(0, rows, 1)?.reshape(d)?;
        let db = packed.narrow(0, rows + 1, 1)?.reshape(d)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// Backward of [`LayerNorm`]: inputs (x, w, dy), output (rows + 2, D) = [dx; dw; db].
struct LayerNormGrad {
    eps: f64,
}

fn layer_norm_bwd<T: Elem>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    s3: &CpuStorage,
    l3: &Layout,
    eps: f64,
) -> candle_core::Result<Vec<T>> {
    let (rows, d) = rows_of(l1)?;
    let (x, w, g) = (
        values::<T>(s1, l1)?,
        values::<T>(s2, l2)?,
        values::<T>(s3, l3)?,
    );
    let mut out = vec![T::zero(); (rows + 2) * d];
    let (dx, dwb) = out.split_at_mut(rows * d);
    let per = rows_per_task(d) * d;
    let n = T::from(d).unwrap_or_else(T::one);
    // Each task writes its rows of dx and returns its partial sums of dw and db.
    let partial = dx
        .par_chunks_mut(per)
        .zip(x.par_chunks(per).zip(g.par_chunks(per)))
        .map(|(dxs, (xs, gs))| {
            let mut acc = vec![T::zero(); 2 * d];
            for ((dxr, xr), gr) in dxs
                .chunks_exact_mut(d)
                .zip(xs.chunks_exact(d))
                .zip(gs.chunks_exact(d))
            {
                let (mean, rstd) = moments(xr, eps);
                let (mut sum_gw, mut sum_gw_xhat) = (T::zero(), T::zero());
                for i in 0..d {
                    let xhat = (xr[i] - mean) * rstd;
                    let gw = gr[i] * w[i];
                    sum_gw += gw;
                    sum_gw_xhat += gw * xhat;
                    acc[i] += gr[i] * xhat;
                    acc[d + i] += gr[i];
                }
                let (m1, m2) = (sum_gw / n, sum_gw_xhat / n);
                for i in 0..d {
                    let xhat = (xr[i] - mean) * rstd;
                    dxr[i] = rstd * (gr[i] * w[i] - m1 - xhat * m2);
                }
            }
            acc
        })
        .collect::<Vec<_>>();
    for acc in partial {
        for (o, a) in dwb.iter_mut().zip(acc) {
            *o += a;
        }
    }
    Ok(out)
}

impl CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "samtm-layer-norm-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (rows, d) = rows_of(l1)?;
        let out = dispatch!(
            self.name(),
            s1,
            layer_norm_bwd(s1, l1, s2, l2, s3, l3, self.eps)
        )?;
        Ok((out, Shape::from((rows + 2, d))))
    }
}

/// Layer norm over the last dim with weight `w` and bias `b` (both of the last dim's size).
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    Ok(x.apply_op3(w, b, LayerNorm { eps })?)
}

// ---------------------------------------------------------------------------------------------
// Softmax over the last dim (rows may hold -inf: masked entries get 0).

struct Softmax;

fn softmax_fwd<T: Elem>(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<T>> {
    let (_, d) = rows_of(l)?;
    let x = values::<T>(s, l)?;
    let mut out = vec![T::zero(); x.len()];
    let per = rows_per_task(d) * d;
    out.par_chunks_mut(per)
        .zip(x.par_chunks(per))
        .for_each(|(o, xs)| {
            for (orow, xrow) in o.chunks_exact_mut(d).zip(xs.chunks_exact(d)) {
                let max = xrow
                    .iter()
                    .fold(T::neg_infinity(), |a, &v| Float::max(a, v));
                let mut sum = T::zero();
                for (y, &v) in orow.iter_mut().zip(xrow) {
                    *y = (v - max).exp();
                    sum += *y;
                }
                let inv = sum.recip();
                orow.iter_mut().for_each(|y| *y *= inv);
            }
        });
    Ok(out)
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "samtm-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            dispatch!(self.name(), s, softmax_fwd(s, l))?,
            l.shape().clone(),
        ))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(y.apply_op2_no_bwd(grad, &SoftmaxGrad)?))
    }
}

/// Backward of [`Softmax`]: inputs (y, dy), dx = y * (dy - sum(dy * y)) per row.
struct SoftmaxGrad;

fn softmax_bwd<T: Elem>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let (_, d) = rows_of(l1)?;
    let (y, g) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
    let mut out = vec![T::zero(); y.len()];
    let per = rows_per_task(d) * d;
    out.par_chunks_mut(per)
        .zip(y.par_chunks(per).zip(g.par_chunks(per)))
        .for_each(|(o, (ys, gs))| {
            for ((orow, yrow), grow) in o
                .chunks_exact_mut(d)
                .zip(ys.chunks_exact(d))
                .zip(gs.chunks_exact(d))
            {
                let dot = yrow
                    .iter()
                    .zip(grow)
                    .fold(T::zero(), |a, (&yi, &gi)| a + yi * gi);
                for ((dx, &yi), &gi) in orow.iter_mut().zip(yrow).zip(grow) {
                    *dx = yi * (gi - dot);
                }
            }
        });
    Ok(out)
}

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "samtm-softmax-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            dispatch!(self.name(), s1, softmax_bwd(s1, l1, s2, l2))?,
            l1.shape().clone(),
        ))
    }
}

/// Softmax over the last dim.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    Ok(x.apply_op1(Softmax)?)
}

// ---------------------------------------------------------------------------------------------
// Exact GELU: y = x * Phi(x) = 0.5 x (1 + erf(x / sqrt 2)).

struct Gelu;

fn gelu_fwd<T: Elem>(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<T>> {
    let x = values::<T>(s, l)?;
    let half = T::from(0.5).unwrap_or_else(T::one);
    let inv_sqrt2 = T::from(std::f64::consts::FRAC_1_SQRT_2).unwrap_or_else(T::one);
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(MIN_ELEMS_PER_TASK)
        .zip(x.par_chunks(MIN_ELEMS_PER_TASK))
        .for_each(|(o, xs)| {
            for (y, &v) in o.iter_mut().zip(xs) {
                *y = half * v * (T::one() + (v * inv_sqrt2).erf());
            }
        });
    Ok(out)
}

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "samtm-gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            dispatch!(self.name(), s, gelu_fwd(s, l))?,
            l.shape().clone(),
        ))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(grad, &GeluGrad)?))
    }
}

/// Backward of [`Gelu`]: inputs (x, dy), dx = dy * (Phi(x) + x phi(x)).
struct GeluGrad;

fn gelu_bwd<T: Elem>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let (x, g) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
    if x.len() != g.len() {
        candle_core::bail!("gelu backward: {} values, {} gradients", x.len(), g.len());
    }
    let half = T::from(0.5).unwrap_or_else(T::one);
    let inv_sqrt2 = T::from(std::f64::consts::FRAC_1_SQRT_2).unwrap_or_else(T::one);
    // 1 / sqrt(2 pi)
    let inv_sqrt_2pi = T::from(0.398_942_280_401_432_7).unwrap_or_else(T::one);
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(MIN_ELEMS_PER_TASK)
        .zip(
            x.par_chunks(MIN_ELEMS_PER_TASK)
                .zip(g.par_chunks(MIN_ELEMS_PER_TASK)),
        )
        .for_each(|(o, (xs, gs))| {
            for ((dx, &v), &gi) in o.iter_mut().zip(xs).zip(gs) {
                let cdf = half * (T::one() + (v * inv_sqrt2).erf());
                let pdf = (-half * v * v).exp() * inv_sqrt_2pi;
                *dx = gi * (cdf + v * pdf);
            }
        });
    Ok(out)
}

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "samtm-gelu-erf-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            dispatch!(self.name(), s1, gelu_bwd(s1, l1, s2, l2))?,
            l1.shape().clone(),
        ))
    }
}

/// Exact (erf) GELU, element-wise.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    Ok(x.apply_op1(Gelu)?)
}

#[cfg(test)]
mod tests {
    //! Every backward against central finite differences in f64, and every forward against
    //! candle's own (composed) ops.
    #![allow(clippy::unwrap_used)]

    use candle_core::{DType, Device, Tensor, Var, D};

    use super::*;

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        // A deterministic spread of values (candle's CPU generator cannot be seeded).
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n)
            .map(|i| {
                let t = (i as f64 + 1.0) * 0.618_033_988_749 + seed as f64 * 0.414_213_562;
                ((t.fract() - 0.5) * 4.0) + (i % 3) as f64 * 0.1
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Checks d(sum(f(inputs) * r))/d(input_j) against central differences for every input.
    fn check_grads(inputs: &[Tensor], f: impl Fn(&[Tensor]) -> Tensor) {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let tensors: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let out = f(&tensors);
        let r = randn(out.dims(), 7);
        let loss = (out * &r).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let h = 1e-6;
        for (j, var) in vars.iter().enumerate() {
            let analytic = grads
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let base = inputs[j].flatten_all().unwrap().to_vec1::<f64>().unwrap();
            for i in 0..base.len() {
                let eval = |delta: f64| -> f64 {
                    let mut v = base.clone();
                    v[i] += delta;
                    let mut ins: Vec<Tensor> = inputs.to_vec();
                    ins[j] = Tensor::from_vec(v, inputs[j].dims(), &Device::Cpu).unwrap();
                    (f(&ins) * &r)
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f64>()
                        .unwrap()
                };
                let numeric = (eval(h) - eval(-h)) / (2.0 * h);
                let err = (numeric - analytic[i]).abs();
                assert!(
                    err <= 1e-6 * (1.0 + numeric.abs()),
                    "input {j} element {i}: analytic {} numeric {numeric}",
                    analytic[i]
                );
            }
        }
    }

    fn assert_close(a: &Tensor, b: &Tensor, tol: f64) {
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(d <= tol, "max difference {d}");
    }

    #[test]
    fn layer_norm_backward_matches_finite_differences() {
        let x = randn(&[3, 4, 6], 1);
        let w = randn(&[6], 2);
        let b = randn(&[6], 3);
        check_grads(&[x, w, b], |t| {
            layer_norm(&t[0], &t[1], &t[2], 1e-5).unwrap()
        });
    }

    #[test]
    fn layer_norm_of_a_strided_input_matches_candle() {
        let x = randn(&[6, 5], 4).t().unwrap(); // (5, 6), not contiguous
        assert!(!x.is_contiguous());
        let (w, b) = (randn(&[6], 5), randn(&[6], 6));
        let ours = layer_norm(&x, &w, &b, 1e-5).unwrap();
        let theirs = candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-5).unwrap();
        assert_close(&ours, &theirs, 1e-12);
        check_grads(&[randn(&[6, 5], 4), w, b], |t| {
            layer_norm(&t[0].t().unwrap(), &t[1], &t[2], 1e-5).unwrap()
        });
    }

    #[test]
    fn softmax_backward_matches_finite_differences() {
        check_grads(&[randn(&[2, 3, 7], 8)], |t| softmax_last(&t[0]).unwrap());
    }

    #[test]
    fn masked_attention_backward_matches_finite_differences() {
        // scores = q k^T + block-causal mask (-inf above the blocks), softmax, times v.
        let mask = crate::nn::block_causal_mask(3, 2, &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let (q, k, v) = (
            randn(&[2, 6, 4], 9),
            randn(&[2, 6, 4], 10),
            randn(&[2, 6, 4], 11),
        );
        let m = mask.clone();
        check_grads(&[q, k, v], move |t| {
            let scores = t[0]
                .matmul(&t[1].t().unwrap())
                .unwrap()
                .broadcast_add(&m)
                .unwrap();
            softmax_last(&scores).unwrap().matmul(&t[2]).unwrap()
        });
        // Masked entries are exactly 0 and the forward equals candle's.
        let s = randn(&[6, 6], 12).broadcast_add(&mask).unwrap();
        let y = softmax_last(&s).unwrap();
        assert_eq!(
            y.get(0)
                .unwrap()
                .get(5)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap(),
            0.0
        );
        assert_close(&y, &candle_nn::ops::softmax(&s, D::Minus1).unwrap(), 1e-12);
    }

    #[test]
    fn softmax_of_a_strided_input() {
        let x = randn(&[5, 4], 13).t().unwrap();
        let theirs = candle_nn::ops::softmax(&x, D::Minus1).unwrap();
        assert_close(&softmax_last(&x).unwrap(), &theirs, 1e-12);
        check_grads(&[randn(&[5, 4], 13)], |t| {
            softmax_last(&t[0].t().unwrap()).unwrap()
        });
    }

    #[test]
    fn gelu_backward_matches_finite_differences() {
        let x = randn(&[4, 9], 14);
        assert_close(&gelu_erf(&x).unwrap(), &x.gelu_erf().unwrap(), 1e-12);
        check_grads(&[x], |t| gelu_erf(&t[0]).unwrap());
        check_grads(&[randn(&[9, 4], 15)], |t| {
            gelu_erf(&t[0].t().unwrap()).unwrap()
        });
    }

    #[test]
    fn f32_forward_matches_candle_on_large_inputs() {
        // Large enough to be split over several rayon tasks.
        let x = randn(&[300, 128], 16).to_dtype(DType::F32).unwrap();
        let w = randn(&[128], 17).to_dtype(DType::F32).unwrap();
        let b = randn(&[128], 18).to_dtype(DType::F32).unwrap();
        assert_close(
            &layer_norm(&x, &w, &b, 1e-5).unwrap(),
            &candle_nn::ops::layer_norm(&x, &w, &b, 1e-5).unwrap(),
            1e-5,
        );
        assert_close(
            &softmax_last(&x).unwrap(),
            &candle_nn::ops::softmax_last_dim(&x).unwrap(),
            1e-6,
        );
        assert_close(&gelu_erf(&x).unwrap(), &x.gelu_erf().unwrap(), 1e-6);
    }

    #[test]
    fn layer_norm_weight_gradients_sum_over_every_task() {
        // dw and db are sums over rows computed in several parallel tasks.
        let x = Var::from_tensor(&randn(&[400, 64], 19)).unwrap();
        let w = Var::from_tensor(&randn(&[64], 20)).unwrap();
        let b = Var::from_tensor(&randn(&[64], 21)).unwrap();
        let y = layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let db = g.get(b.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        assert!(db.iter().all(|v| (v - 400.0).abs() < 1e-9), "{db:?}");
        let slow =
            candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5)
                .unwrap();
        let gs = slow.sum_all().unwrap().backward().unwrap();
        assert_close(
            g.get(w.as_tensor()).unwrap(),
            gs.get(w.as_tensor()).unwrap(),
            1e-9,
        );
    }
}
