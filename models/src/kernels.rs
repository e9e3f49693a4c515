//! Fused CPU kernels with analytic backward passes: dense layers, layer norm, softmax over the
//! last dim, exact (erf) GELU, batch norm over rows (+ ReLU), dropout, whole scaled dot-product
//! attention, and the two networks' first layers on raw frames (the planner's patch embedding,
//! the policy's k7 s2 conv), as candle `CustomOp`s.
//!
//! candle 0.11's fused layer norm and softmax have no backward pass, so a training graph had to
//! use composed versions (a dozen element-wise ops, each a serial loop with its own buffer and
//! its own backward). These kernels make one pass over the rows (parallel over rows with
//! rayon), and their backward is one more pass computed from the saved input or output. The
//! networks use them in training and inference alike. f32 and f64 (the finite-difference tests
//! run in f64); inputs may be strided (they are gathered once).

use std::borrow::Cow;
use std::cell::Cell;
use std::thread::LocalKey;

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
trait Elem:
    WithDType + Float + std::ops::AddAssign + std::ops::MulAssign + Send + Sync + 'static
{
    fn erf(self) -> Self;
    /// row[i] = e^(row[i] - max), the softmax numerators, in place: a polynomial for f32
    /// (vectorised, AVX2 where the CPU has it), the exact exponential for f64.
    fn exp_shifted(row: &mut [Self], max: Self);
    /// This thread's reusable scratch vector of this type (see [`with_scratch`]).
    fn scratch() -> &'static LocalKey<Cell<Vec<Self>>>;
}

thread_local! {
    static SCRATCH_F32: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
    static SCRATCH_F64: Cell<Vec<f64>> = const { Cell::new(Vec::new()) };
}

/// Runs `f` with this thread's scratch vector, kept from call to call: an unfolding buffer is
/// allocated once per thread instead of once per step (2.4 MB per frame for the policy's first
/// conv). The vector is taken out for the call, so a nested call gets an empty one of its own.
fn with_scratch<T: Elem, R>(f: impl FnOnce(&mut Vec<T>) -> R) -> R {
    let mut v = T::scratch().with(Cell::take);
    let r = f(&mut v);
    T::scratch().with(|c| c.set(v));
    r
}

impl Elem for f32 {
    fn erf(self) -> Self {
        erf_f32_rational(self)
    }
    fn exp_shifted(row: &mut [Self], max: Self) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA (checked just above), the only requirement of a
            // `target_feature` function; the function itself is safe code.
            #[allow(unsafe_code)]
            unsafe {
                exp_shifted_avx2(row, max)
            };
            return;
        }
        exp_shifted_f32(row, max);
    }
    fn scratch() -> &'static LocalKey<Cell<Vec<Self>>> {
        &SCRATCH_F32
    }
}

/// erf for f32 as x P(x^2) / Q(x^2) on |x| <= 4 (erf(4) = 1 - 1.5e-8), fitted here by
/// iteratively reweighted least squares; maximum absolute error 4e-7 in f32 arithmetic
/// (`erf_f32_rational_is_close_to_erf`). No branches and no calls, so GELU's loops vectorise;
/// candle's `erf_f32` (libm) was 5-12 % of a planner training step. Q has positive coefficients
/// only, so it has no pole for x^2 >= 0.
#[inline(always)]
fn erf_f32_rational(x: f32) -> f32 {
    const P: [f32; 6] = [
        std::f32::consts::FRAC_2_SQRT_PI, // erf'(0)
        0.194_368_8,
        0.053_214_71,
        0.003_921_373,
        0.000_285_895_2,
        1.985_672_5e-6,
    ];
    const Q: [f32; 6] = [
        1.0,
        0.505_586_74,
        0.115_695,
        0.015_280_752,
        0.001_195_811_1,
        3.748_038_2e-5,
    ];
    let a = x.abs().min(4.0);
    let y = a * a;
    let p = ((((P[5] * y + P[4]) * y + P[3]) * y + P[2]) * y + P[1]) * y + P[0];
    let q = ((((Q[5] * y + Q[4]) * y + Q[3]) * y + Q[2]) * y + Q[1]) * y + Q[0];
    (a * p / q).min(1.0).copysign(x)
}

/// The largest value of `row` (-inf when empty; NaNs are skipped, as `Float::max` does),
/// in eight lanes so that the loop vectorises (a fold over `max` does not: it must keep the
/// order for NaNs).
#[inline]
fn row_max<T: Elem>(row: &[T]) -> T {
    let mut lanes = [T::neg_infinity(); 8];
    let mut chunks = row.chunks_exact(8);
    for c in &mut chunks {
        for (m, &v) in lanes.iter_mut().zip(c) {
            if v > *m {
                *m = v;
            }
        }
    }
    let tail = chunks.remainder().iter();
    tail.chain(&lanes)
        .fold(T::neg_infinity(), |m, &v| if v > m { v } else { m })
}

/// The sum of `row` in eight partial sums (vectorises; the order differs from a sequential
/// sum by rounding only).
#[inline]
fn row_sum<T: Elem>(row: &[T]) -> T {
    let mut lanes = [T::zero(); 8];
    let mut chunks = row.chunks_exact(8);
    for c in &mut chunks {
        for (acc, &v) in lanes.iter_mut().zip(c) {
            *acc += v;
        }
    }
    let tail = chunks.remainder().iter().fold(T::zero(), |a, &v| a + v);
    lanes.iter().fold(tail, |a, &v| a + v)
}

/// e^x for f32 without a call, so the softmax loops vectorise (libm's `expf` was 3.5 % of a
/// training step): x = n ln 2 + r with |r| <= ln 2 / 2, e^r by its Taylor polynomial of degree
/// 7 (truncation below 3e-9), 2^n built in the exponent bits. Relative error within 2.5e-7 of
/// `f32::exp` (`exp_f32_poly_is_close_to_exp`); 0 below -87 (e^-87 = 1.6e-38, the smallest
/// normal f32 is 1.2e-38) and +inf's stand-in above 88.
#[inline(always)]
fn exp_f32_poly(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer (|v| < 2^22).
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(-87.0, 88.0);
    let n = (xc * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else {
        p * scale
    }
}

#[inline(always)]
fn exp_shifted_f32(row: &mut [f32], max: f32) {
    row.iter_mut().for_each(|v| *v = exp_f32_poly(*v - max));
}

/// [`exp_shifted_f32`] compiled for AVX2 + FMA (8 lanes instead of SSE2's 4; the build targets
/// plain x86-64). The same arithmetic: Rust never fuses a multiply and an add on its own.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn exp_shifted_avx2(row: &mut [f32], max: f32) {
    exp_shifted_f32(row, max);
}

impl Elem for f64 {
    fn erf(self) -> Self {
        candle_core::cpu::erf::erf_f64(self)
    }
    fn exp_shifted(row: &mut [Self], max: Self) {
        row.iter_mut().for_each(|v| *v = (*v - max).exp());
    }
    fn scratch() -> &'static LocalKey<Cell<Vec<Self>>> {
        &SCRATCH_F64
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
    // Rows contiguous in the last dim (a transpose of the leading dims, a narrow of the last):
    // copy whole rows.
    if let (Some(&row), Some(&1)) = (dims.last(), stride.last()) {
        if row > 0 && dims.len() > 1 {
            let lead = &dims[..dims.len() - 1];
            let mut idx = vec![0usize; lead.len()];
            for _ in 0..n / row {
                let off =
                    l.start_offset() + idx.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>();
                out.extend_from_slice(&data[off..off + row]);
                for d in (0..lead.len()).rev() {
                    idx[d] += 1;
                    if idx[d] < lead[d] {
                        break;
                    }
                    idx[d] = 0;
                }
            }
            return Ok(Cow::Owned(out));
        }
    }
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

/// Rows of `x` (..., D) with a weight and a bias of D values each: (D, x, w, b).
type RowInputs<'a, T> = (usize, Cow<'a, [T]>, Cow<'a, [T]>, Cow<'a, [T]>);

fn row_inputs<'a, T: WithDType>(
    name: &str,
    (s1, l1): (&'a CpuStorage, &Layout),
    (s2, l2): (&'a CpuStorage, &Layout),
    (s3, l3): (&'a CpuStorage, &Layout),
) -> candle_core::Result<RowInputs<'a, T>> {
    let (_, d) = rows_of(l1)?;
    let (x, w, b) = (
        values::<T>(s1, l1)?,
        values::<T>(s2, l2)?,
        values::<T>(s3, l3)?,
    );
    if w.len() != d || b.len() != d {
        candle_core::bail!(
            "{name}: weight/bias of {}/{} for rows of {d}",
            w.len(),
            b.len()
        );
    }
    Ok((d, x, w, b))
}

/// Gradients of x (rows, D) and of two D-vectors from a packed (rows + 2, D) [dx; dw; db].
type RowGrads = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

fn unpack_row_grads(packed: &Tensor, x: &Tensor) -> candle_core::Result<RowGrads> {
    let d = x.dims().last().copied().unwrap_or(1);
    let rows = x.elem_count() / d.max(1);
    let dx = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
    let dw = packed.narrow(0, rows, 1)?.reshape(d)?;
    let db = packed.narrow(0, rows + 1, 1)?.reshape(d)?;
    Ok((Some(dx), Some(dw), Some(db)))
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
    let (d, x, w, b) = row_inputs::<T>("layer_norm", (s1, l1), (s2, l2), (s3, l3))?;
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
        // One pass: dx in the first rows, then dw, then db.
        let packed = x.apply_op3_no_bwd(w, grad, &LayerNormGrad { eps: self.eps })?;
        unpack_row_grads(&packed, x)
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
                let max = row_max(xrow);
                orow.copy_from_slice(xrow);
                T::exp_shifted(orow, max);
                let sum = row_sum(orow);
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

// ---------------------------------------------------------------------------------------------
// Batch norm over rows (training mode): every column normalised with the mean and biased
// variance of that column over all rows, then y = xhat * w + b, optionally ReLU'd. This is
// BatchNorm2d on a channels-last (pixels, channels) matrix. candle_nn's BatchNorm wants the
// channels at dim 1 and builds a dozen graph nodes on the full activation (transposes,
// contiguous copies, broadcast ops), each with its own buffers and its own backward: on the
// policy's 64x64x8 feature maps that was most of a training step.

struct RowBatchNorm {
    eps: f64,
    relu: bool,
}

/// Element-wise sum of per-chunk partial sums, in chunk order. Training must give the same
/// result for the same seed: rayon's `reduce` and `fold` group the chunks as the work
/// stealing happens to split them, and floating-point addition is not associative, so
/// their sums (and a whole run, through training's sensitivity) changed from run to run.
fn sum_in_order<T: Copy + std::ops::AddAssign + num_traits::Zero>(
    parts: Vec<Vec<T>>,
    len: usize,
) -> Vec<T> {
    let mut parts = parts.into_iter();
    let mut total = parts.next().unwrap_or_else(|| vec![T::zero(); len]);
    for part in parts {
        total.iter_mut().zip(part).for_each(|(a, b)| *a += b);
    }
    total
}

/// Images per group of the k7 s2 conv's weight gradient (each group one task).
const WGRAD_GROUP: usize = 4;

/// Per-column (mean, biased variance) over the rows of an (n, d) matrix, accumulated in f64
/// (a column can span hundreds of thousands of rows), in two passes.
fn column_stats<T: Elem>(x: &[T], d: usize) -> (Vec<f64>, Vec<f64>) {
    let rows = x.len() / d.max(1);
    let per = rows_per_task(d) * d;
    let sum_cols = |f: &(dyn Fn(usize, T) -> f64 + Sync)| -> Vec<f64> {
        let parts: Vec<Vec<f64>> = x
            .par_chunks(per)
            .map(|xs| {
                let mut acc = vec![0f64; d];
                for row in xs.chunks_exact(d) {
                    for (i, (a, &v)) in acc.iter_mut().zip(row).enumerate() {
                        *a += f(i, v);
                    }
                }
                acc
            })
            .collect();
        sum_in_order(parts, d)
    };
    let n = rows.max(1) as f64;
    let mean: Vec<f64> = sum_cols(&|_, v| WithDType::to_f64(v))
        .into_iter()
        .map(|s| s / n)
        .collect();
    let var: Vec<f64> = sum_cols(&|i, v| {
        let c = WithDType::to_f64(v) - mean[i];
        c * c
    })
    .into_iter()
    .map(|s| s / n)
    .collect();
    (mean, var)
}

/// Per-column (mean, 1 / sqrt(var + eps)) in the element type.
fn column_norm<T: Elem>(x: &[T], d: usize, eps: f64) -> (Vec<T>, Vec<T>) {
    let (mean, var) = column_stats(x, d);
    let cast = |v: f64| T::from(v).unwrap_or_else(T::zero);
    (
        mean.iter().map(|&m| cast(m)).collect(),
        var.iter().map(|&v| cast(1.0 / (v + eps).sqrt())).collect(),
    )
}

fn row_batch_norm_fwd<T: Elem>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    s3: &CpuStorage,
    l3: &Layout,
    op: &RowBatchNorm,
) -> candle_core::Result<Vec<T>> {
    let (d, x, w, b) = row_inputs::<T>("batch_norm_rows", (s1, l1), (s2, l2), (s3, l3))?;
    let (mean, rstd) = column_norm(&x, d, op.eps);
    // Per column y = x * scale + shift.
    let scale: Vec<T> = rstd.iter().zip(w.iter()).map(|(&r, &wi)| r * wi).collect();
    let shift: Vec<T> = (0..d).map(|i| b[i] - mean[i] * scale[i]).collect();
    let mut out = vec![T::zero(); x.len()];
    let per = rows_per_task(d) * d;
    out.par_chunks_mut(per)
        .zip(x.par_chunks(per))
        .for_each(|(o, xs)| {
            for (orow, xrow) in o.chunks_exact_mut(d).zip(xs.chunks_exact(d)) {
                for i in 0..d {
                    let y = xrow[i] * scale[i] + shift[i];
                    orow[i] = if op.relu && y < T::zero() {
                        T::zero()
                    } else {
                        y
                    };
                }
            }
        });
    Ok(out)
}

impl CustomOp3 for RowBatchNorm {
    fn name(&self) -> &'static str {
        "samtm-row-batch-norm"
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
            row_batch_norm_fwd(s1, l1, s2, l2, s3, l3, self)
        )?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // The ReLU's gate is recomputed from x, w and b, so the grad op takes both vectors.
        let wb = Tensor::stack(&[w, b], 0)?;
        let packed = x.apply_op3_no_bwd(
            &wb,
            grad,
            &RowBatchNormGrad {
                eps: self.eps,
                relu: self.relu,
            },
        )?;
        unpack_row_grads(&packed, x)
    }
}

/// Backward of [`RowBatchNorm`]: inputs (x, [w; b], dy), output (rows + 2, D) = [dx; dw; db].
struct RowBatchNormGrad {
    eps: f64,
    relu: bool,
}

fn row_batch_norm_bwd<T: Elem>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    s3: &CpuStorage,
    l3: &Layout,
    op: &RowBatchNormGrad,
) -> candle_core::Result<Vec<T>> {
    let (rows, d) = rows_of(l1)?;
    let (x, wb, g) = (
        values::<T>(s1, l1)?,
        values::<T>(s2, l2)?,
        values::<T>(s3, l3)?,
    );
    if wb.len() != 2 * d || g.len() != x.len() {
        candle_core::bail!("batch_norm_rows backward: shapes do not match rows of {d}");
    }
    let (w, b) = wb.split_at(d);
    let (mean, rstd) = column_norm(&x, d, op.eps);
    let per = rows_per_task(d) * d;
    // The incoming gradient behind the ReLU's gate (y > 0, as the forward's y < 0 -> 0).
    let gated = |xv: T, gv: T, i: usize| -> (T, T) {
        let xhat = (xv - mean[i]) * rstd[i];
        let open = !op.relu || xhat * w[i] + b[i] >= T::zero();
        (xhat, if open { gv } else { T::zero() })
    };
    // Pass 1: per-column sums of g and g * xhat (= db and dw).
    let sums = x
        .par_chunks(per)
        .zip(g.par_chunks(per))
        .map(|(xs, gs)| {
            let mut acc = vec![T::zero(); 2 * d];
            for (xr, gr) in xs.chunks_exact(d).zip(gs.chunks_exact(d)) {
                for i in 0..d {
                    let (xhat, gv) = gated(xr[i], gr[i], i);
                    acc[i] += gv * xhat;
                    acc[d + i] += gv;
                }
            }
            acc
        })
        .collect::<Vec<_>>();
    let sums = sum_in_order(sums, 2 * d);
    let n = T::from(rows.max(1)).unwrap_or_else(T::one);
    let (dw, db) = sums.split_at(d);
    // dx = w * rstd * (g - mean(g) - xhat * mean(g * xhat)), column by column.
    let mut out = vec![T::zero(); (rows + 2) * d];
    let (dx, tail) = out.split_at_mut(rows * d);
    dx.par_chunks_mut(per)
        .zip(x.par_chunks(per).zip(g.par_chunks(per)))
        .for_each(|(dxs, (xs, gs))| {
            for ((dxr, xr), gr) in dxs
                .chunks_exact_mut(d)
                .zip(xs.chunks_exact(d))
                .zip(gs.chunks_exact(d))
            {
                for i in 0..d {
                    let (xhat, gv) = gated(xr[i], gr[i], i);
                    dxr[i] = w[i] * rstd[i] * (gv - db[i] / n - xhat * dw[i] / n);
                }
            }
        });
    tail[..d].copy_from_slice(dw);
    tail[d..].copy_from_slice(db);
    Ok(out)
}

impl CustomOp3 for RowBatchNormGrad {
    fn name(&self) -> &'static str {
        "samtm-row-batch-norm-grad"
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
            row_batch_norm_bwd(s1, l1, s2, l2, s3, l3, self)
        )?;
        Ok((out, Shape::from((rows + 2, d))))
    }
}

/// Training-mode batch norm of the rows of `x` (..., D): each of the D columns normalised with
/// its own batch mean and biased variance, scaled by `w` and shifted by `b`, then ReLU'd when
/// `relu`. One graph node; see [`column_moments`] for the running statistics.
pub fn batch_norm_rows(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64, relu: bool) -> Result<Tensor> {
    Ok(x.apply_op3(w, b, RowBatchNorm { eps, relu })?)
}

struct ColumnMoments;

fn column_moments_fwd<T: Elem>(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<T>> {
    let (_, d) = rows_of(l)?;
    let x = values::<T>(s, l)?;
    let (mean, var) = column_stats(&x, d);
    Ok(mean
        .into_iter()
        .chain(var)
        .map(|v| T::from(v).unwrap_or_else(T::zero))
        .collect())
}

impl CustomOp1 for ColumnMoments {
    fn name(&self) -> &'static str {
        "samtm-column-moments"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, d) = rows_of(l)?;
        Ok((
            dispatch!(self.name(), s, column_moments_fwd(s, l))?,
            Shape::from((2, d)),
        ))
    }
}

/// (2, D): the per-column mean and biased variance over the rows of `x` (..., D), with no
/// gradient (for a BatchNorm's running statistics).
pub fn column_moments(x: &Tensor) -> Result<Tensor> {
    Ok(x.detach().apply_op1_no_bwd(&ColumnMoments)?)
}

// ---------------------------------------------------------------------------------------------
// Dropout: y = x * keep / (1 - p), keep drawn per element from a hash of (seed, index), so the
// backward regenerates the same mask instead of storing it. candle_nn's dropout is five graph
// nodes (rand, compare, cast, multiply, scale) on the full tensor, attention maps included.

struct Dropout {
    p: f32,
    seed: u64,
}

/// splitmix64's output function: a well-mixed 64-bit hash of `z`.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn dropout_fwd<T: Elem>(s: &CpuStorage, l: &Layout, op: &Dropout) -> candle_core::Result<Vec<T>> {
    let x = values::<T>(s, l)?;
    let (threshold, scale) = dropout_threshold(op.p);
    let scale = T::from(scale).unwrap_or_else(T::one);
    let base = mix64(op.seed);
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(MIN_ELEMS_PER_TASK)
        .zip(x.par_chunks(MIN_ELEMS_PER_TASK))
        .enumerate()
        .for_each(|(c, (o, xs))| {
            let start = (c * MIN_ELEMS_PER_TASK) as u64;
            for (j, (y, &v)) in o.iter_mut().zip(xs).enumerate() {
                if kept(base, start + j as u64, threshold) {
                    *y = v * scale;
                }
            }
        });
    Ok(out)
}

impl CustomOp1 for Dropout {
    fn name(&self) -> &'static str {
        "samtm-dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            dispatch!(self.name(), s, dropout_fwd(s, l, self))?,
            l.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // The same mask and scale on the gradient: the same op with the same seed.
        let same = Dropout {
            p: self.p,
            seed: self.seed,
        };
        Ok(Some(grad.apply_op1_no_bwd(&same)?))
    }
}

/// Draws for successive dropout calls; each call's mask comes from its own seed.
static DROPOUT_CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Inverted dropout with probability `p` in [0, 1): each element zeroed with probability p,
/// the rest scaled by 1 / (1 - p). One graph node, its backward one pass with the same mask.
/// Inside a training shard ([`crate::shard::in_shard`]) the seed comes from the shard's stream.
pub fn dropout(x: &Tensor, p: f32) -> Result<Tensor> {
    let seed = crate::shard::next_dropout_seed().unwrap_or_else(|| {
        let call = DROPOUT_CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        mix64(call ^ 0x5eed_d20b_0000_0000)
    });
    dropout_seeded(x, p, seed)
}

/// [`dropout`] with an explicit seed (the same seed gives the same mask).
pub fn dropout_seeded(x: &Tensor, p: f32, seed: u64) -> Result<Tensor> {
    if !(0.0..1.0).contains(&p) {
        return Err(crate::error::ModelError::InvalidConfig {
            reason: format!("dropout probability {p} is outside [0, 1)"),
        });
    }
    Ok(x.apply_op1(Dropout { p, seed })?)
}

// ---------------------------------------------------------------------------------------------
// Attention: O = dropout(softmax(scale * Q K^T + mask)) V, per group (batch x head), as one
// graph node. The composed version built four nodes on the (groups, Lq, Lk) score tensor (the
// largest activation of the policy: 32 x 2 x 193 x 193 per layer), and candle's backward gives
// every node a zeroed gradient buffer plus an add; here the scores live in a per-group scratch
// buffer that stays in cache, and the backward recomputes them instead of saving them.

/// A row-major matrix view with explicit strides (elements), for the GEMM calls.
#[derive(Clone, Copy)]
struct MatRef<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a, T> MatRef<'a, T> {
    /// A contiguous row-major (rows, cols) matrix.
    fn rows(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose, without copying.
    fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
        }
    }

    /// Whether every element the strides address lies inside `data`.
    fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride
                < self.data.len()
    }
}

/// dst (a.rows x b.cols, contiguous row-major) = alpha * a b, on the calling thread.
fn matmul_into<T: Elem + 'static>(dst: &mut [T], a: MatRef<'_, T>, b: MatRef<'_, T>, alpha: T) {
    gemm_into(dst, false, a, b, alpha);
}

/// As `matmul_into`, with dst contiguous column-major (element (i, j) at j * a.rows + i).
fn matmul_into_col_major<T: Elem + 'static>(
    dst: &mut [T],
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    alpha: T,
) {
    gemm_into(dst, true, a, b, alpha);
}

fn gemm_into<T: Elem + 'static>(
    dst: &mut [T],
    dst_col_major: bool,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    alpha: T,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    // Checked, not assumed: these bounds are what makes the raw-pointer call below sound.
    assert!(
        b.rows == k && dst.len() == m * n && a.in_bounds() && b.in_bounds(),
        "attention matmul: ({m}x{k}) x ({}x{n}) into {}",
        b.rows,
        dst.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        dst.iter_mut().for_each(|v| *v = T::zero());
        return;
    }
    let signed = |v: usize| v as isize;
    let (dst_cs, dst_rs) = if dst_col_major { (m, 1) } else { (1, n) };
    // SAFETY: dst holds exactly m x n elements, written with row stride dst_rs and column
    // stride dst_cs (n, 1 row-major or 1, m column-major: every element inside dst);
    // a and b address only elements inside their slices (checked above); dst does not alias
    // a or b (it is a distinct &mut slice); read_dst is false, so dst's prior contents are
    // never read; Parallelism::None keeps the call on this thread (the caller parallelises).
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            signed(dst_cs),
            signed(dst_rs),
            false,
            a.data.as_ptr(),
            signed(a.col_stride),
            signed(a.row_stride),
            b.data.as_ptr(),
            signed(b.col_stride),
            signed(b.row_stride),
            T::zero(),
            alpha,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Shapes of one attention call: `groups` independent (Lq x D) x (Lk x D) problems.
#[derive(Clone, Copy, Debug)]
struct AttnDims {
    groups: usize,
    lq: usize,
    lk: usize,
    d: usize,
    dv: usize,
}

impl AttnDims {
    fn of(q: &Layout, k: &Layout, v: &Layout) -> candle_core::Result<Self> {
        let split = |l: &Layout| -> candle_core::Result<(usize, usize, usize)> {
            let dims = l.dims();
            if dims.len() < 2 {
                candle_core::bail!("attention: inputs need at least 2 dims, got {dims:?}");
            }
            let (r, c) = (dims[dims.len() - 2], dims[dims.len() - 1]);
            Ok((dims[..dims.len() - 2].iter().product(), r, c))
        };
        let ((gq, lq, d), (gk, lk, dk), (gv, lv, dv)) = (split(q)?, split(k)?, split(v)?);
        if gq != gk || gq != gv || dk != d || lv != lk {
            candle_core::bail!(
                "attention: q {:?}, k {:?}, v {:?} do not match",
                q.dims(),
                k.dims(),
                v.dims()
            );
        }
        Ok(Self {
            groups: gq,
            lq,
            lk,
            d,
            dv,
        })
    }
}

/// The settings of one attention call (shared by the forward and its backward).
#[derive(Clone, Debug)]
struct Attention {
    scale: f64,
    /// Additive (Lq, Lk) mask (0 or -inf), broadcast over the groups.
    mask: Option<Vec<f64>>,
    /// Dropout on the attention probabilities: (p, seed).
    dropout: Option<(f32, u64)>,
}

/// Keep-threshold and rescale of a dropout probability (see [`dropout_fwd`]).
fn dropout_threshold(p: f32) -> (u64, f64) {
    (
        (f64::from(p) * 4_294_967_296.0) as u64,
        1.0 / (1.0 - f64::from(p)),
    )
}

/// Whether element `index` survives dropout under the mask of `base` (a mixed seed).
fn kept(base: u64, index: u64, threshold: u64) -> bool {
    (mix64(base ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15)) >> 32) >= threshold
}

impl Attention {
    /// Fills `p` (Lq x Lk) with softmax(scale * q k^T + mask) of group `g`; with dropout, also
    /// `keep` with the dropout factors (0 or 1 / (1 - p)) of each probability.
    fn probabilities<T: Elem + 'static>(
        &self,
        dims: AttnDims,
        g: usize,
        (q, k): (&[T], &[T]),
        mask: Option<&[T]>,
        p: &mut [T],
        keep: &mut [T],
    ) {
        let AttnDims { lq, lk, d, .. } = dims;
        let scale = T::from(self.scale).unwrap_or_else(T::one);
        matmul_into(p, MatRef::rows(q, lq, d), MatRef::rows(k, lk, d).t(), scale);
        for (i, row) in p.chunks_exact_mut(lk).enumerate() {
            if let Some(m) = mask {
                for (v, &mv) in row.iter_mut().zip(&m[i * lk..(i + 1) * lk]) {
                    *v += mv;
                }
            }
            let max = row_max(row);
            if max == T::neg_infinity() {
                // A fully masked row attends nothing.
                row.iter_mut().for_each(|v| *v = T::zero());
                continue;
            }
            T::exp_shifted(row, max);
            let sum = row_sum(row);
            let inv = sum.recip();
            row.iter_mut().for_each(|v| *v *= inv);
        }
        if let Some((prob, seed)) = self.dropout {
            let (threshold, rescale) = dropout_threshold(prob);
            let rescale = T::from(rescale).unwrap_or_else(T::one);
            let base = mix64(seed);
            let start = (g * lq * lk) as u64;
            for (j, f) in keep.iter_mut().enumerate() {
                *f = if kept(base, start + j as u64, threshold) {
                    rescale
                } else {
                    T::zero()
                };
            }
        }
    }

    fn mask_as<T: Elem>(&self) -> Option<Vec<T>> {
        self.mask.as_ref().map(|m| {
            m.iter()
                .map(|&v| T::from(v).unwrap_or_else(T::neg_infinity))
                .collect()
        })
    }

    fn check_mask(&self, dims: AttnDims) -> candle_core::Result<()> {
        match &self.mask {
            Some(m) if m.len() != dims.lq * dims.lk => candle_core::bail!(
                "attention: mask of {} values for {}x{} scores",
                m.len(),
                dims.lq,
                dims.lk
            ),
            _ => Ok(()),
        }
    }
}

fn attention_fwd<T: Elem + 'static>(
    op: &Attention,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    s3: &CpuStorage,
    l3: &Layout,
) -> candle_core::Result<Vec<T>> {
    let dims = AttnDims::of(l1, l2, l3)?;
    op.check_mask(dims)?;
    let (q, k, v) = (
        values::<T>(s1, l1)?,
        values::<T>(s2, l2)?,
        values::<T>(s3, l3)?,
    );
    Ok(attention_groups_fwd(op, dims, &q, &k, &v))
}

/// The attention of every group: q (groups, Lq, D), k (groups, Lk, D), v (groups, Lk, Dv),
/// contiguous; returns (groups, Lq, Dv).
fn attention_groups_fwd<T: Elem + 'static>(
    op: &Attention,
    dims: AttnDims,
    q: &[T],
    k: &[T],
    v: &[T],
) -> Vec<T> {
    let AttnDims { lq, lk, d, dv, .. } = dims;
    let mask = op.mask_as::<T>();
    let mut out = vec![T::zero(); dims.groups * lq * dv];
    if out.is_empty() {
        return out;
    }
    let keep_len = if op.dropout.is_some() { lq * lk } else { 0 };
    out.par_chunks_mut(lq * dv).enumerate().for_each_init(
        || (vec![T::zero(); lq * lk], vec![T::zero(); keep_len]),
        |(p, keep), (g, o)| {
            let (qg, kg) = (
                &q[g * lq * d..(g + 1) * lq * d],
                &k[g * lk * d..(g + 1) * lk * d],
            );
            op.probabilities(dims, g, (qg, kg), mask.as_deref(), p, keep);
            if op.dropout.is_some() {
                p.iter_mut().zip(keep.iter()).for_each(|(a, &f)| *a *= f);
            }
            let vg = &v[g * lk * dv..(g + 1) * lk * dv];
            matmul_into(
                o,
                MatRef::rows(p, lq, lk),
                MatRef::rows(vg, lk, dv),
                T::one(),
            );
        },
    );
    out
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "samtm-attention"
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
        let dims = AttnDims::of(l1, l2, l3)?;
        let mut shape = l1.dims().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = dims.dv;
        }
        let out = dispatch!(self.name(), s1, attention_fwd(self, s1, l1, s2, l2, s3, l3))?;
        Ok((out, Shape::from(shape)))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // One pass over the groups: [dq | dk | dv] flattened, then split.
        let qkv = Tensor::cat(&[q.flatten_all()?, k.flatten_all()?, v.flatten_all()?], 0)?;
        let packed = qkv.apply_op2_no_bwd(
            grad,
            &AttentionGrad {
                op: self.clone(),
                q: q.shape().clone(),
                k: k.shape().clone(),
                v: v.shape().clone(),
            },
        )?;
        let (nq, nk) = (q.elem_count(), k.elem_count());
        let dq = packed.narrow(0, 0, nq)?.reshape(q.shape())?;
        let dk = packed.narrow(0, nq, nk)?.reshape(k.shape())?;
        let dv = packed
            .narrow(0, nq + nk, v.elem_count())?
            .reshape(v.shape())?;
        Ok((Some(dq), Some(dk), Some(dv)))
    }
}

/// Backward of [`Attention`]: inputs ([q | k | v] flattened, dO), output [dq | dk | dv].
struct AttentionGrad {
    op: Attention,
    q: Shape,
    k: Shape,
    v: Shape,
}

fn attention_bwd<T: Elem + 'static>(
    op: &AttentionGrad,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let dims = AttnDims::of(
        &Layout::contiguous(op.q.clone()),
        &Layout::contiguous(op.k.clone()),
        &Layout::contiguous(op.v.clone()),
    )?;
    op.op.check_mask(dims)?;
    let AttnDims {
        groups,
        lq,
        lk,
        d,
        dv,
    } = dims;
    let (qkv, go) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
    let (nq, nk, nv) = (groups * lq * d, groups * lk * d, groups * lk * dv);
    if qkv.len() != nq + nk + nv || go.len() != groups * lq * dv {
        candle_core::bail!("attention backward: inputs do not match {dims:?}");
    }
    let (q, rest) = qkv.split_at(nq);
    let (k, v) = rest.split_at(nk);
    Ok(attention_groups_bwd(&op.op, dims, (q, k, v), &go))
}

/// The backward of [`attention_groups_fwd`] for the output gradient `go` (groups, Lq, Dv):
/// [dq | dk | dv], each in its input's layout.
fn attention_groups_bwd<T: Elem + 'static>(
    op: &Attention,
    dims: AttnDims,
    (q, k, v): (&[T], &[T], &[T]),
    go: &[T],
) -> Vec<T> {
    let AttnDims {
        groups,
        lq,
        lk,
        d,
        dv,
    } = dims;
    let (nq, nk, nv) = (q.len(), k.len(), v.len());
    let mask = op.mask_as::<T>();
    let scale = T::from(op.scale).unwrap_or_else(T::one);
    let mut out = vec![T::zero(); nq + nk + nv];
    if groups == 0 || lq == 0 || lk == 0 {
        return out;
    }
    let (dq, rest) = out.split_at_mut(nq);
    let (dk, dvs) = rest.split_at_mut(nk);
    let dropout = op.dropout.is_some();
    let chunk = |n: usize| n.max(1);
    dq.par_chunks_mut(chunk(lq * d))
        .zip(dk.par_chunks_mut(chunk(lk * d)))
        .zip(dvs.par_chunks_mut(chunk(lk * dv)))
        .enumerate()
        .for_each_init(
            || {
                let n = lq * lk;
                (vec![T::zero(); n], vec![T::zero(); n], vec![T::zero(); n])
            },
            |(p, keep, dp), (g, ((dqg, dkg), dvg))| {
                let qg = &q[g * lq * d..(g + 1) * lq * d];
                let kg = &k[g * lk * d..(g + 1) * lk * d];
                let vg = &v[g * lk * dv..(g + 1) * lk * dv];
                let gog = &go[g * lq * dv..(g + 1) * lq * dv];
                op.probabilities(dims, g, (qg, kg), mask.as_deref(), p, keep);
                // dV = P'^T dO, with P' = P * keep (reusing `dp` for P').
                let used: &[T] = if dropout {
                    dp.iter_mut()
                        .zip(p.iter().zip(keep.iter()))
                        .for_each(|(o, (&a, &f))| *o = a * f);
                    dp
                } else {
                    p
                };
                matmul_into(
                    dvg,
                    MatRef::rows(used, lq, lk).t(),
                    MatRef::rows(gog, lq, dv),
                    T::one(),
                );
                // dP' = dO V^T, then dP = dP' * keep.
                matmul_into(
                    dp,
                    MatRef::rows(gog, lq, dv),
                    MatRef::rows(vg, lk, dv).t(),
                    T::one(),
                );
                if dropout {
                    dp.iter_mut().zip(keep.iter()).for_each(|(a, &f)| *a *= f);
                }
                // dS = P * (dP - rowsum(dP * P)), into dp.
                for (dprow, prow) in dp.chunks_exact_mut(lk).zip(p.chunks_exact(lk)) {
                    let dot = dprow
                        .iter()
                        .zip(prow)
                        .fold(T::zero(), |a, (&x, &y)| a + x * y);
                    for (x, &y) in dprow.iter_mut().zip(prow) {
                        *x = y * (*x - dot);
                    }
                }
                // dQ = scale dS K, dK = scale dS^T Q.
                matmul_into(
                    dqg,
                    MatRef::rows(dp, lq, lk),
                    MatRef::rows(kg, lk, d),
                    scale,
                );
                matmul_into(
                    dkg,
                    MatRef::rows(dp, lq, lk).t(),
                    MatRef::rows(qg, lq, d),
                    scale,
                );
            },
        );
    out
}

impl CustomOp2 for AttentionGrad {
    fn name(&self) -> &'static str {
        "samtm-attention-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let n = self.q.elem_count() + self.k.elem_count() + self.v.elem_count();
        Ok((
            dispatch!(self.name(), s1, attention_bwd(self, s1, l1, s2, l2))?,
            Shape::from(n),
        ))
    }
}

/// Scaled dot-product attention over the last two dims: q (..., Lq, D), k (..., Lk, D),
/// v (..., Lk, Dv) with the same leading dims; returns softmax(scale q k^T + mask) v, shape
/// (..., Lq, Dv). `mask` is an additive (Lq, Lk) mask (0 or -inf) shared by every group;
/// `dropout` > 0 drops attention probabilities (training). One graph node, with an analytic
/// backward.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
    dropout: f32,
) -> Result<Tensor> {
    attention_seeded(
        q,
        k,
        v,
        mask,
        scale,
        dropout,
        attention_dropout_seed(dropout),
    )
}

/// [`attention`] with an explicit dropout seed.
pub fn attention_seeded(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
    dropout: f32,
    seed: u64,
) -> Result<Tensor> {
    Ok(q.apply_op3(k, v, Attention::new(mask, scale, dropout, seed)?)?)
}

/// The dropout seed of one attention call: the shard's stream in a sharded training step, a
/// process-wide counter otherwise (0 without dropout).
fn attention_dropout_seed(dropout: f32) -> u64 {
    if dropout <= 0.0 {
        return 0;
    }
    crate::shard::next_dropout_seed().unwrap_or_else(|| {
        mix64(DROPOUT_CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed) ^ 0xa77e_0000)
    })
}

impl Attention {
    fn new(mask: Option<&Tensor>, scale: f64, dropout: f32, seed: u64) -> Result<Self> {
        if !(0.0..1.0).contains(&dropout) {
            return Err(crate::error::ModelError::InvalidConfig {
                reason: format!("attention dropout {dropout} is outside [0, 1)"),
            });
        }
        let mask = match mask {
            Some(m) => Some(
                m.to_dtype(candle_core::DType::F64)?
                    .flatten_all()?
                    .to_vec1::<f64>()?,
            ),
            None => None,
        };
        Ok(Self {
            scale,
            mask,
            dropout: (dropout > 0.0).then_some((dropout, seed)),
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Attention read straight from the projections' outputs. Split into heads with candle ops, one
// layer's q, k and v were 4 graph nodes (the planner: two narrows, two reshapes) to 15 (the
// policy: narrow, reshape, transpose and copy per tensor, and back), and candle's backward gives
// each node a zeroed gradient buffer and an add. Here the heads are gathered into the groups'
// rows inside the op, and the backward writes the gradient in the projection's own layout.

/// Copies head rows out of a projection output into group-major rows: for batch item `bi`,
/// head `hi` and position `li`, dst[((bi h + hi) l + li) dh ..][..dh] =
/// src[(bi l + li) row + offset + hi dh ..][..dh].
fn heads_to_groups<T: Elem>(
    src: &[T],
    (row, offset): (usize, usize),
    (b, l, h, dh): (usize, usize, usize, usize),
) -> Vec<T> {
    let mut dst = vec![T::zero(); b * h * l * dh];
    if dst.is_empty() {
        return dst;
    }
    let fill = |(g, dg): (usize, &mut [T])| {
        let (bi, hi) = (g / h, g % h);
        for (li, out) in dg.chunks_exact_mut(dh).enumerate() {
            let at = (bi * l + li) * row + offset + hi * dh;
            out.copy_from_slice(&src[at..at + dh]);
        }
    };
    if dst.len() < MIN_ELEMS_PER_TASK {
        dst.chunks_mut(l * dh).enumerate().for_each(fill);
    } else {
        dst.par_chunks_mut(l * dh).enumerate().for_each(fill);
    }
    dst
}

/// The inverse of [`heads_to_groups`]: writes group-major rows `src` into the head columns of
/// `dst` (rows of `row` values, the heads from column `offset`).
fn groups_to_heads<T: Elem>(
    dst: &mut [T],
    (row, offset): (usize, usize),
    src: &[T],
    (_, l, h, dh): (usize, usize, usize, usize),
) {
    if src.is_empty() {
        return;
    }
    let fill = |(bi, db): (usize, &mut [T])| {
        for hi in 0..h {
            let g = &src[(bi * h + hi) * l * dh..(bi * h + hi + 1) * l * dh];
            for (li, rowv) in g.chunks_exact(dh).enumerate() {
                let at = li * row + offset + hi * dh;
                db[at..at + dh].copy_from_slice(rowv);
            }
        }
    };
    if src.len() < MIN_ELEMS_PER_TASK {
        dst.chunks_mut(l * row).enumerate().for_each(fill);
    } else {
        dst.par_chunks_mut(l * row).enumerate().for_each(fill);
    }
}

/// (B, L, last) of a rank-3 layout.
fn dims3_of(name: &str, l: &Layout) -> candle_core::Result<(usize, usize, usize)> {
    match l.dims() {
        &[b, n, c] => Ok((b, n, c)),
        other => candle_core::bail!("{name}: expected (batch, length, features), got {other:?}"),
    }
}

/// Attention on one (B, L, 3 H dh) projection [q | k | v] (each H heads of dh, as a ViT's qkv
/// layer writes them); the output is (B, L, H dh), heads side by side.
#[derive(Clone, Debug)]
struct PackedAttention {
    op: Attention,
    heads: usize,
}

impl PackedAttention {
    /// (B, L, H, dh) of the input, checked.
    fn sizes(&self, l: &Layout) -> candle_core::Result<(usize, usize, usize, usize)> {
        let (b, n, c) = dims3_of("packed attention", l)?;
        if self.heads == 0 || c % (3 * self.heads) != 0 {
            candle_core::bail!(
                "packed attention: {c} features are not q, k, v of {} heads",
                self.heads
            );
        }
        let sizes = (b, n, self.heads, c / (3 * self.heads));
        self.op.check_mask(Self::dims(sizes))?;
        Ok(sizes)
    }

    fn dims(sizes: (usize, usize, usize, usize)) -> AttnDims {
        let (b, n, h, dh) = sizes;
        AttnDims {
            groups: b * h,
            lq: n,
            lk: n,
            d: dh,
            dv: dh,
        }
    }
}

impl CustomOp1 for PackedAttention {
    fn name(&self) -> &'static str {
        "samtm-packed-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, n, h, dh) = self.sizes(l)?;
        let out = dispatch!(self.name(), s, fwd_packed(self, s, l))?;
        Ok((out, Shape::from((b, n, h * dh))))
    }

    fn bwd(
        &self,
        qkv: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(qkv.apply_op2_no_bwd(
            grad,
            &PackedAttentionGrad(self.clone()),
        )?))
    }
}

fn fwd_packed<T: Elem>(
    op: &PackedAttention,
    s: &CpuStorage,
    l: &Layout,
) -> candle_core::Result<Vec<T>> {
    let sizes = op.sizes(l)?;
    let (b, n, h, dh) = sizes;
    let qkv = values::<T>(s, l)?;
    let inner = h * dh;
    let part = |i: usize| heads_to_groups(&qkv, (3 * inner, i * inner), sizes);
    let (q, k, v) = (part(0), part(1), part(2));
    let og = attention_groups_fwd(&op.op, PackedAttention::dims(sizes), &q, &k, &v);
    let mut out = vec![T::zero(); b * n * inner];
    groups_to_heads(&mut out, (inner, 0), &og, sizes);
    Ok(out)
}

/// Backward of [`PackedAttention`]: inputs (qkv, dO), output dqkv in qkv's layout.
struct PackedAttentionGrad(PackedAttention);

fn bwd_packed<T: Elem>(
    op: &PackedAttention,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let sizes = op.sizes(l1)?;
    let (b, n, h, dh) = sizes;
    let inner = h * dh;
    if l2.dims() != [b, n, inner] {
        candle_core::bail!("packed attention backward: dO {:?}", l2.dims());
    }
    let (qkv, go) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
    let part = |i: usize| heads_to_groups(&qkv, (3 * inner, i * inner), sizes);
    let (q, k, v) = (part(0), part(1), part(2));
    let gog = heads_to_groups(&go, (inner, 0), sizes);
    let grads = attention_groups_bwd(&op.op, PackedAttention::dims(sizes), (&q, &k, &v), &gog);
    let mut out = vec![T::zero(); qkv.len()];
    for (i, g) in grads.chunks_exact(q.len().max(1)).enumerate().take(3) {
        groups_to_heads(&mut out, (3 * inner, i * inner), g, sizes);
    }
    Ok(out)
}

impl CustomOp2 for PackedAttentionGrad {
    fn name(&self) -> &'static str {
        "samtm-packed-attention-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let out = dispatch!(self.name(), s1, bwd_packed(&self.0, s1, l1, s2, l2))?;
        Ok((out, l1.shape().clone()))
    }
}

/// Multi-query attention on the projections q (B, L, H dh) and kv (B, L, 2 dh) = [k | v], one
/// key/value head shared by the H query heads: the rows (l, h) of q attend the same L keys, so
/// q needs no gathering and the output (B, L, H dh) is laid out as the groups' rows.
#[derive(Clone, Debug)]
struct SharedKvAttention {
    op: Attention,
    heads: usize,
}

impl SharedKvAttention {
    /// (B, L, H, dh), checked.
    fn sizes(
        &self,
        lq: &Layout,
        lkv: &Layout,
    ) -> candle_core::Result<(usize, usize, usize, usize)> {
        let (b, n, c) = dims3_of("shared-kv attention q", lq)?;
        let (bk, nk, ck) = dims3_of("shared-kv attention kv", lkv)?;
        let dh = ck / 2;
        if (bk, nk) != (b, n) || ck % 2 != 0 || self.heads == 0 || c != self.heads * dh {
            candle_core::bail!(
                "shared-kv attention: q {:?} and kv {:?} are not {} heads over one key/value head",
                lq.dims(),
                lkv.dims(),
                self.heads
            );
        }
        if self.op.mask.is_some() {
            candle_core::bail!("shared-kv attention takes no mask");
        }
        Ok((b, n, self.heads, dh))
    }

    fn dims((b, n, h, dh): (usize, usize, usize, usize)) -> AttnDims {
        AttnDims {
            groups: b,
            lq: n * h,
            lk: n,
            d: dh,
            dv: dh,
        }
    }
}

fn fwd_shared_kv<T: Elem>(
    op: &SharedKvAttention,
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
) -> candle_core::Result<Vec<T>> {
    let (b, n, h, dh) = op.sizes(l1, l2)?;
    let (q, kv) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
    let kv_sizes = (b, n, 1, dh);
    let k = heads_to_groups(&kv, (2 * dh, 0), kv_sizes);
    let v = heads_to_groups(&kv, (2 * dh, dh), kv_sizes);
    Ok(attention_groups_fwd(
        &op.op,
        SharedKvAttention::dims((b, n, h, dh)),
        &q,
        &k,
        &v,
    ))
}

impl CustomOp2 for SharedKvAttention {
    fn name(&self) -> &'static str {
        "samtm-shared-kv-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let out = dispatch!(self.name(), s1, fwd_shared_kv(self, (s1, l1), (s2, l2)))?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        kv: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        // One pass over the groups: [dq | dkv] flattened, then split.
        let packed = q.apply_op3_no_bwd(kv, grad, &SharedKvAttentionGrad(self.clone()))?;
        let nq = q.elem_count();
        let dq = packed.narrow(0, 0, nq)?.reshape(q.shape())?;
        let dkv = packed.narrow(0, nq, kv.elem_count())?.reshape(kv.shape())?;
        Ok((Some(dq), Some(dkv)))
    }
}

/// Backward of [`SharedKvAttention`]: inputs (q, kv, dO), output [dq | dkv] flattened.
struct SharedKvAttentionGrad(SharedKvAttention);

fn bwd_shared_kv<T: Elem>(
    op: &SharedKvAttention,
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    (s3, l3): (&CpuStorage, &Layout),
) -> candle_core::Result<Vec<T>> {
    let sizes = op.sizes(l1, l2)?;
    let (b, n, _, dh) = sizes;
    if l3.dims() != l1.dims() {
        candle_core::bail!("shared-kv attention backward: dO {:?}", l3.dims());
    }
    let (q, kv, go) = (
        values::<T>(s1, l1)?,
        values::<T>(s2, l2)?,
        values::<T>(s3, l3)?,
    );
    let kv_sizes = (b, n, 1, dh);
    let k = heads_to_groups(&kv, (2 * dh, 0), kv_sizes);
    let v = heads_to_groups(&kv, (2 * dh, dh), kv_sizes);
    let mut grads = attention_groups_bwd(&op.op, SharedKvAttention::dims(sizes), (&q, &k, &v), &go);
    // [dq | dk | dv] -> [dq | dkv], dk and dv interleaved per position as kv holds them.
    let nq = q.len();
    let mut dkv = vec![T::zero(); kv.len()];
    let (dk, dv) = grads[nq..].split_at(k.len());
    groups_to_heads(&mut dkv, (2 * dh, 0), dk, kv_sizes);
    groups_to_heads(&mut dkv, (2 * dh, dh), dv, kv_sizes);
    grads.truncate(nq);
    grads.extend_from_slice(&dkv);
    Ok(grads)
}

impl CustomOp3 for SharedKvAttentionGrad {
    fn name(&self) -> &'static str {
        "samtm-shared-kv-attention-grad"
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
        let n = l1.shape().elem_count() + l2.shape().elem_count();
        let out = dispatch!(
            self.name(),
            s1,
            bwd_shared_kv(&self.0, (s1, l1), (s2, l2), (s3, l3))
        )?;
        Ok((out, Shape::from(n)))
    }
}

/// Scaled dot-product attention on a ViT-style qkv projection (B, L, 3 H dh): [q | k | v] along
/// the last dim, each H heads of dh. Returns (B, L, H dh), the heads side by side, as
/// `attention` on the split heads would after its transpose back; `mask` is an additive (L, L)
/// mask. One graph node: the heads are gathered inside.
pub fn attention_packed(
    qkv: &Tensor,
    heads: usize,
    mask: Option<&Tensor>,
    scale: f64,
    dropout: f32,
) -> Result<Tensor> {
    attention_packed_seeded(
        qkv,
        heads,
        mask,
        scale,
        dropout,
        attention_dropout_seed(dropout),
    )
}

/// [`attention_packed`] with an explicit dropout seed.
pub fn attention_packed_seeded(
    qkv: &Tensor,
    heads: usize,
    mask: Option<&Tensor>,
    scale: f64,
    dropout: f32,
    seed: u64,
) -> Result<Tensor> {
    let op = PackedAttention {
        op: Attention::new(mask, scale, dropout, seed)?,
        heads,
    };
    Ok(qkv.apply_op1(op)?)
}

/// Multi-query attention: q (B, L, H dh), kv (B, L, 2 dh) = [k | v] of one key/value head that
/// all H query heads share. Returns (B, L, H dh). One graph node: k and v are read from kv
/// inside, and the backward writes kv's gradient in its layout.
pub fn attention_shared_kv(
    q: &Tensor,
    kv: &Tensor,
    heads: usize,
    scale: f64,
    dropout: f32,
) -> Result<Tensor> {
    attention_shared_kv_seeded(
        q,
        kv,
        heads,
        scale,
        dropout,
        attention_dropout_seed(dropout),
    )
}

/// [`attention_shared_kv`] with an explicit dropout seed.
pub fn attention_shared_kv_seeded(
    q: &Tensor,
    kv: &Tensor,
    heads: usize,
    scale: f64,
    dropout: f32,
    seed: u64,
) -> Result<Tensor> {
    let op = SharedKvAttention {
        op: Attention::new(None, scale, dropout, seed)?,
        heads,
    };
    Ok(q.apply_op2(kv, op)?)
}

/// Rows per parallel GEMM task.
const MATMUL_ROWS_PER_TASK: usize = 1024;

// ---------------------------------------------------------------------------------------------
// Dense layer y = x W^T + b over the last dim of x, as one graph node. Composed from candle ops
// it was five (reshape, transpose, matmul, broadcast add, reshape), and candle's backward gives
// every node a zero-filled gradient buffer plus an add, and sums the bias gradient with a
// strided reduction: together about a fifth of a planner training step. Here the bias is added
// while the output rows are in cache, and the backward is two GEMMs and one pass of column sums.

struct Linear {
    bias: bool,
}

fn linear_fwd<T: Elem + 'static>(
    x: (&CpuStorage, &Layout),
    w: (&CpuStorage, &Layout),
    b: Option<(&CpuStorage, &Layout)>,
) -> candle_core::Result<Vec<T>> {
    let (rows, k) = rows_of(x.1)?;
    let w_dims = w.1.dims();
    if w_dims.len() != 2 || w_dims[1] != k {
        candle_core::bail!("linear: weight {w_dims:?} for inputs of {k}");
    }
    let n = w_dims[0];
    let (xs, ws) = (values::<T>(x.0, x.1)?, values::<T>(w.0, w.1)?);
    let bias = match b {
        Some((s, l)) => Some(values::<T>(s, l)?),
        None => None,
    };
    if let Some(bv) = bias.as_ref().filter(|b| b.len() != n) {
        candle_core::bail!("linear: a bias of {} values for {n} outputs", bv.len());
    }
    let mut out = vec![T::zero(); rows * n];
    if out.is_empty() {
        return Ok(out);
    }
    let wt = MatRef::rows(&ws, n, k).t();
    // At least one task per thread (a GEMM of a few thousand rows is a training step's
    // typical size), at most MATMUL_ROWS_PER_TASK rows each.
    let per = rows
        .div_ceil(rayon::current_num_threads().max(1))
        .clamp(64, MATMUL_ROWS_PER_TASK);
    out.par_chunks_mut(per * n)
        .zip(xs.par_chunks(per * k))
        .for_each(|(o, xr)| {
            matmul_into(o, MatRef::rows(xr, xr.len() / k, k), wt, T::one());
            if let Some(b) = &bias {
                for row in o.chunks_exact_mut(n) {
                    row.iter_mut().zip(b.iter()).for_each(|(y, &bi)| *y += bi);
                }
            }
        });
    Ok(out)
}

fn linear_shape(x: &Layout, w: &Layout) -> Shape {
    let mut shape = x.dims().to_vec();
    if let (Some(last), Some(&n)) = (shape.last_mut(), w.dims().first()) {
        *last = n;
    }
    Shape::from(shape)
}

/// The backward of [`Linear`]: dx = dY W, dW = dY^T X, db = the column sums of dY.
fn linear_bwd(
    x: &Tensor,
    w: &Tensor,
    grad: &Tensor,
    bias: bool,
) -> candle_core::Result<(Tensor, Tensor, Option<Tensor>)> {
    let (n, k) = w.dims2()?;
    let rows = x.elem_count() / k.max(1);
    let g = grad.reshape((rows, n))?;
    let dx = g.matmul(w)?.reshape(x.shape())?;
    let dw = g.t()?.matmul(&x.reshape((rows, k))?)?;
    let db = if bias {
        Some(g.apply_op1_no_bwd(&ColumnSums)?)
    } else {
        None
    };
    Ok((dx, dw, db))
}

impl CustomOp2 for Linear {
    fn name(&self) -> &'static str {
        "samtm-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        Ok((
            dispatch!(
                CustomOp2::name(self),
                s1,
                linear_fwd((s1, l1), (s2, l2), None)
            )?,
            linear_shape(l1, l2),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = linear_bwd(x, w, grad, false)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "samtm-linear-bias"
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
        Ok((
            dispatch!(
                CustomOp3::name(self),
                s1,
                linear_fwd((s1, l1), (s2, l2), Some((s3, l3)))
            )?,
            linear_shape(l1, l2),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = linear_bwd(x, w, grad, self.bias)?;
        Ok((Some(dx), Some(dw), db))
    }
}

/// Sums over the rows of a (rows, N) matrix: N values. Each task sums a block of rows into
/// its own N accumulators (row after row, so the loop runs along memory); the blocks' sums
/// are then added.
struct ColumnSums;

fn column_sums<T: Elem>(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<T>> {
    let (rows, n) = rows_of(l)?;
    let g = values::<T>(s, l)?;
    let per = rows_per_task(n) * 4;
    let partial: Vec<Vec<T>> = g
        .par_chunks(per * n)
        .map(|block| {
            let mut acc = vec![T::zero(); n];
            for row in block.chunks_exact(n) {
                acc.iter_mut().zip(row).for_each(|(a, &v)| *a += v);
            }
            acc
        })
        .collect();
    let mut out = vec![T::zero(); n];
    for p in &partial {
        out.iter_mut().zip(p).for_each(|(o, &v)| *o += v);
    }
    debug_assert!(rows == 0 || !partial.is_empty());
    Ok(out)
}

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "samtm-column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let n = l.dims().last().copied().unwrap_or(1);
        Ok((
            dispatch!(self.name(), s, column_sums(s, l))?,
            Shape::from(n),
        ))
    }
}

/// `x W^T (+ b)` over the last dim of `x` (..., K), W (N, K), b (N): one node with an
/// analytic backward for all three.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    Ok(match b {
        Some(b) => x.apply_op3(w, b, Linear { bias: true })?,
        None => x.apply_op2(w, Linear { bias: false })?,
    })
}

// ---------------------------------------------------------------------------------------------
// The planner's patch embedding on raw frames: y[b, patch] = W (scale * x_patch + shift), with
// the patches (row-major, each channel-major: (c, i, j), the Conv2d weight layout) gathered one
// row of patches at a time into this thread's scratch and multiplied there. Composed from
// candle ops it was an affine pass and an unfolding copy of every frame (each the size of the
// f32 frames) before the GEMM, per step. Weight gradient only: the frames need none.

struct PatchEmbed {
    patch: usize,
    scale: f64,
    shift: f64,
}

impl PatchEmbed {
    /// (scale, shift) in the element type.
    fn affine<T: Elem>(&self) -> (T, T) {
        (
            T::from(self.scale).unwrap_or_else(T::one),
            T::from(self.shift).unwrap_or_else(T::zero),
        )
    }
}

/// (B, C, H, W, D, K) of a patch embedding of `images` by `w` (D, K = C p p).
fn patch_dims(op: &PatchEmbed, images: &Layout, w: &Layout) -> candle_core::Result<[usize; 6]> {
    let p = op.patch;
    let (b, c, h, wd) = match images.dims() {
        &[b, c, h, w] if p > 0 && h % p == 0 && w % p == 0 => (b, c, h, w),
        d => candle_core::bail!(
            "patch embedding: images must be (B, C, H, W) in {p}-pixel patches, got {d:?}"
        ),
    };
    match w.dims() {
        &[d, k] if k == c * p * p => Ok([b, c, h, wd, d, k]),
        d => candle_core::bail!("patch embedding: weight {d:?} for {c}-channel {p}x{p} patches"),
    }
}

/// Row `py` of `img`'s patches (C, H, W), scaled and shifted, into `out` (every element
/// written): row-major, `out[px * K + kk]` (W/p rows of K = C p p), or with `col_major`,
/// `out[kk * (W/p) + px]`, value `kk` of patch `px`.
fn gather_patch_row<T: Elem>(
    img: &[T],
    (c, h, w): (usize, usize, usize),
    (p, py): (usize, usize),
    (scale, shift): (T, T),
    out: &mut [T],
    col_major: bool,
) {
    let (per_row, k) = (w / p, c * p * p);
    for px in 0..per_row {
        for ci in 0..c {
            for i in 0..p {
                let at = ci * h * w + (py * p + i) * w + px * p;
                let src = &img[at..at + p];
                let kk = (ci * p + i) * p;
                if col_major {
                    for (j, &v) in src.iter().enumerate() {
                        out[(kk + j) * per_row + px] = v * scale + shift;
                    }
                } else {
                    for (o, &v) in out[px * k + kk..][..p].iter_mut().zip(src) {
                        *o = v * scale + shift;
                    }
                }
            }
        }
    }
}

fn patch_embed_fwd<T: Elem + 'static>(
    op: &PatchEmbed,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let [b, c, h, w, d, k] = patch_dims(op, l1, l2)?;
    let (x, wt) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
    let (p, per_row) = (op.patch, w / op.patch);
    let affine = op.affine::<T>();
    let tokens = (h / p) * per_row;
    let mut out = vec![T::zero(); b * tokens * d];
    if out.is_empty() {
        return Ok(out);
    }
    let wmat = MatRef::rows(&wt, d, k).t();
    out.par_chunks_mut(tokens * d)
        .enumerate()
        .for_each(|(i, o)| {
            let img = &x[i * c * h * w..(i + 1) * c * h * w];
            // The patches column-major and the product column-major, then transposed into
            // place: gemm then runs this (W/p x K) x (K x D) product without packing either
            // operand when W/p is a multiple of its SIMD width. Row-major, it packed one on
            // every call into a buffer sized from the CPU's caches (294,912 bytes per patch
            // row on a 2 MiB-L2 EPYC: an allocation per request; tests/tests/zero_copy_candle.rs).
            with_scratch(|buf| {
                buf.clear();
                buf.resize(per_row * (k + d), T::zero());
                let (cols, prod) = buf.split_at_mut(per_row * k);
                for (py, rows) in o.chunks_exact_mut(per_row * d).enumerate() {
                    gather_patch_row(img, (c, h, w), (p, py), affine, cols, true);
                    let patches = MatRef::rows(cols, k, per_row).t();
                    matmul_into_col_major(prod, patches, wmat, T::one());
                    for (r, row) in rows.chunks_exact_mut(d).enumerate() {
                        for (j, v) in row.iter_mut().enumerate() {
                            *v = prod[j * per_row + r];
                        }
                    }
                }
            })
        });
    Ok(out)
}

/// The gathered patches themselves, (B * P, K): what the weight gradient multiplies.
fn patch_unfold<T: Elem>(
    op: &PatchEmbed,
    s: &CpuStorage,
    l: &Layout,
    k: usize,
) -> candle_core::Result<Vec<T>> {
    let (b, c, h, w) = l.shape().dims4()?;
    if k != c * op.patch * op.patch {
        candle_core::bail!("patch unfolding: {k} values per patch for {c} channels");
    }
    let x = values::<T>(s, l)?;
    let p = op.patch;
    let affine = op.affine::<T>();
    let row = (w / p) * k;
    let mut out = vec![T::zero(); b * (h / p) * row];
    out.par_chunks_mut((h / p) * row)
        .enumerate()
        .for_each(|(i, o)| {
            let img = &x[i * c * h * w..(i + 1) * c * h * w];
            for (py, dst) in o.chunks_exact_mut(row).enumerate() {
                gather_patch_row(img, (c, h, w), (p, py), affine, dst, false);
            }
        });
    Ok(out)
}

/// [`patch_unfold`] as a graph-free op (for the backward pass).
struct PatchUnfold<'a>(&'a PatchEmbed, usize);

impl CustomOp1 for PatchUnfold<'_> {
    fn name(&self) -> &'static str {
        "samtm-patch-unfold"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, _, h, w) = l.shape().dims4()?;
        let rows = b * (h / self.0.patch) * (w / self.0.patch);
        Ok((
            dispatch!(self.name(), s, patch_unfold(self.0, s, l, self.1))?,
            Shape::from((rows, self.1)),
        ))
    }
}

impl CustomOp2 for PatchEmbed {
    fn name(&self) -> &'static str {
        "samtm-patch-embed"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let [b, _, h, w, d, _] = patch_dims(self, l1, l2)?;
        let tokens = (h / self.patch) * (w / self.patch);
        Ok((
            dispatch!(self.name(), s1, patch_embed_fwd(self, s1, l1, s2, l2))?,
            Shape::from((b, tokens, d)),
        ))
    }

    fn bwd(
        &self,
        images: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (d, k) = w.dims2()?;
        let cols = images.apply_op1_no_bwd(&PatchUnfold(self, k))?;
        let rows = cols.dim(0)?;
        // dW = dY^T X over all patches of all frames; no gradient for the frames.
        let dw = grad.reshape((rows, d))?.t()?.matmul(&cols)?;
        Ok((None, Some(dw)))
    }
}

/// Patch embedding of raw frames `images` (B, C, H, W): (B, (H/p)(W/p), D) tokens, patches
/// row-major, each `W (scale * patch + shift)` with the patch channel-major and W (D, C p p).
/// The frames get no gradient.
pub fn patch_embed(
    images: &Tensor,
    w: &Tensor,
    patch: usize,
    scale: f64,
    shift: f64,
) -> Result<Tensor> {
    Ok(images.apply_op2(
        w,
        PatchEmbed {
            patch,
            scale,
            shift,
        },
    )?)
}

// ---------------------------------------------------------------------------------------------
// The policy's first conv (k7, s2, p3, no bias) on raw frames, unfolded one image at a time into
// a scratch buffer that stays in cache, weight gradient only (the frames need none). Unfolding
// the whole batch first wrote a (B x 4096 x 147) tensor per step (154 MB at B = 64) and read it
// back twice; this was a quarter of a policy training step.

/// Kernel size, stride and padding of [`conv_k7s2p3`].
const CONV_K: usize = 7;
const CONV_STRIDE: usize = 2;
const CONV_PAD: usize = 3;

/// Output side of the k7 s2 p3 conv for an input side.
fn conv_out(side: usize) -> usize {
    (side + 2 * CONV_PAD - CONV_K) / CONV_STRIDE + 1
}

/// One image (C, H, W) -> its (OH * OW, C * 7 * 7) patches times `scale`, zero padded; row =
/// output position (row-major), column = (channel, ky, kx), the Conv2d weight layout.
fn unfold_k7s2p3<T: Elem>(img: &[T], (c, h, w): (usize, usize, usize), scale: T, out: &mut Vec<T>) {
    let (oh, ow) = (conv_out(h), conv_out(w));
    out.clear();
    out.reserve(oh * ow * c * CONV_K * CONV_K);
    for oy in 0..oh {
        for ox in 0..ow {
            // Padded coordinates: input pixel (iy - 3, ix - 3).
            let x0 = CONV_STRIDE * ox;
            let interior = x0 >= CONV_PAD && x0 + CONV_K - CONV_PAD <= w;
            for ci in 0..c {
                let plane = &img[ci * h * w..(ci + 1) * h * w];
                for ky in 0..CONV_K {
                    let iy = CONV_STRIDE * oy + ky;
                    if iy < CONV_PAD || iy - CONV_PAD >= h {
                        out.extend(std::iter::repeat_n(T::zero(), CONV_K));
                        continue;
                    }
                    let src = &plane[(iy - CONV_PAD) * w..(iy - CONV_PAD + 1) * w];
                    if interior {
                        let row = &src[x0 - CONV_PAD..x0 - CONV_PAD + CONV_K];
                        out.extend(row.iter().map(|&v| v * scale));
                    } else {
                        out.extend((x0..x0 + CONV_K).map(|ix| {
                            if ix >= CONV_PAD && ix - CONV_PAD < w {
                                src[ix - CONV_PAD] * scale
                            } else {
                                T::zero()
                            }
                        }));
                    }
                }
            }
        }
    }
}

/// Shapes of a conv call: images (B, C, H, W), weight (M, C * 49).
fn conv_dims(
    images: &Layout,
    w: &Layout,
) -> candle_core::Result<(usize, usize, usize, usize, usize)> {
    let (b, c, h, wd) = match images.dims() {
        &[b, c, h, w] => (b, c, h, w),
        d => candle_core::bail!("conv k7 s2: images must be (B, C, H, W), got {d:?}"),
    };
    match w.dims() {
        &[m, k] if k == c * CONV_K * CONV_K => Ok((b, c, h, wd, m)),
        d => candle_core::bail!("conv k7 s2: weight {d:?} for {c} input channels"),
    }
}

struct ConvK7S2 {
    scale: f64,
}

fn conv_fwd<T: Elem>(
    op: &ConvK7S2,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let (b, c, h, w, m) = conv_dims(l1, l2)?;
    let (x, wt) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
    let (p, k) = (conv_out(h) * conv_out(w), c * CONV_K * CONV_K);
    let scale = T::from(op.scale).unwrap_or_else(T::one);
    let mut out = vec![T::zero(); b * p * m];
    if out.is_empty() {
        return Ok(out);
    }
    let wmat = MatRef::rows(&wt, m, k).t();
    out.par_chunks_mut(p * m).enumerate().for_each(|(i, o)| {
        with_scratch(|cols| {
            unfold_k7s2p3(
                &x[i * c * h * w..(i + 1) * c * h * w],
                (c, h, w),
                scale,
                cols,
            );
            matmul_into(o, MatRef::rows(cols, p, k), wmat, T::one());
        })
    });
    Ok(out)
}

impl CustomOp2 for ConvK7S2 {
    fn name(&self) -> &'static str {
        "samtm-conv-k7s2p3"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, _, h, w, m) = conv_dims(l1, l2)?;
        Ok((
            dispatch!(self.name(), s1, conv_fwd(self, s1, l1, s2, l2))?,
            Shape::from((b, conv_out(h) * conv_out(w), m)),
        ))
    }

    fn bwd(
        &self,
        images: &Tensor,
        _w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let dw = images.apply_op2_no_bwd(grad, &ConvK7S2WeightGrad { scale: self.scale })?;
        Ok((None, Some(dw)))
    }
}

/// dW of [`ConvK7S2`]: inputs (images, dY (B, P, M)), output (M, C * 49) = sum_b dY_b^T cols_b.
struct ConvK7S2WeightGrad {
    scale: f64,
}

fn conv_wgrad<T: Elem>(
    op: &ConvK7S2WeightGrad,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> candle_core::Result<Vec<T>> {
    let (b, c, h, w) = match l1.dims() {
        &[b, c, h, w] => (b, c, h, w),
        d => candle_core::bail!("conv k7 s2 backward: images {d:?}"),
    };
    let (p, k) = (conv_out(h) * conv_out(w), c * CONV_K * CONV_K);
    let m = match l2.dims() {
        &[gb, gp, m] if gb == b && gp == p => m,
        d => candle_core::bail!("conv k7 s2 backward: gradient {d:?} for {b} x {p} outputs"),
    };
    let (x, g) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
    let scale = T::from(op.scale).unwrap_or_else(T::one);
    // Images in fixed groups, each summed in order, then the groups in order: the same sum
    // whatever the threads do (a rayon fold's groups follow the work stealing).
    let groups: Vec<Vec<T>> = (0..b.div_ceil(WGRAD_GROUP))
        .into_par_iter()
        .map(|gi| {
            let (mut cols, mut acc, mut part) =
                (Vec::new(), vec![T::zero(); m * k], vec![T::zero(); m * k]);
            for i in gi * WGRAD_GROUP..((gi + 1) * WGRAD_GROUP).min(b) {
                unfold_k7s2p3(
                    &x[i * c * h * w..(i + 1) * c * h * w],
                    (c, h, w),
                    scale,
                    &mut cols,
                );
                let gt = MatRef::rows(&g[i * p * m..(i + 1) * p * m], p, m).t();
                matmul_into(&mut part, gt, MatRef::rows(&cols, p, k), T::one());
                acc.iter_mut().zip(&part).for_each(|(a, &v)| *a += v);
            }
            acc
        })
        .collect();
    Ok(sum_in_order(groups, m * k))
}

impl CustomOp2 for ConvK7S2WeightGrad {
    fn name(&self) -> &'static str {
        "samtm-conv-k7s2p3-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let c = l1.dims().get(1).copied().unwrap_or(0);
        let m = l2.dims().last().copied().unwrap_or(0);
        Ok((
            dispatch!(self.name(), s1, conv_wgrad(self, s1, l1, s2, l2))?,
            Shape::from((m, c * CONV_K * CONV_K)),
        ))
    }
}

/// Conv2d k7 s2 p3 without bias of `images` (B, C, H, W) times `scale`, with the weight as a
/// (M, C * 7 * 7) matrix; returns channels-last (B, OH * OW, M). The images get no gradient.
pub fn conv_k7s2p3(images: &Tensor, w: &Tensor, scale: f64) -> Result<Tensor> {
    Ok(images.apply_op2(w, ConvK7S2 { scale })?)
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

    /// The temporal transformer's block-causal mask (3 steps of 2 tokens), in f64.
    fn causal_mask_f64() -> Tensor {
        crate::nn::block_causal_mask(3, 2, &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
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
        let mask = causal_mask_f64();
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
    fn erf_f32_rational_is_close_to_erf() {
        let mut worst = 0f64;
        for i in -120_000..=120_000 {
            let x = i as f32 * 5e-5;
            let exact = candle_core::cpu::erf::erf_f64(x as f64);
            worst = worst.max((erf_f32_rational(x) as f64 - exact).abs());
        }
        assert!(worst <= 5e-7, "max error {worst}");
        assert_eq!(erf_f32_rational(1e9), 1.0);
        assert_eq!(erf_f32_rational(-1e9), -1.0);
        assert_eq!(erf_f32_rational(0.0), 0.0);
    }

    #[test]
    fn row_max_and_sum_match_the_sequential_folds() {
        for n in [0usize, 1, 7, 8, 9, 23, 64] {
            let row: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.3).collect();
            let max = row.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
            assert_eq!(row_max(&row), max, "n = {n}");
            let sum: f32 = row.iter().sum();
            assert!((row_sum(&row) - sum).abs() <= 1e-5, "n = {n}");
        }
        assert_eq!(row_max(&[f32::NAN, 1.0, f32::NEG_INFINITY]), 1.0);
    }

    #[test]
    fn exp_shifted_is_the_same_on_every_code_path() {
        let row: Vec<f32> = (0..37).map(|i| (i as f32 * 0.77).sin() * 20.0).collect();
        let max = row_max(&row);
        let (mut dispatched, mut scalar) = (row.clone(), row.clone());
        <f32 as Elem>::exp_shifted(&mut dispatched, max);
        exp_shifted_f32(&mut scalar, max);
        assert_eq!(
            dispatched, scalar,
            "the AVX2 build computes the same numbers"
        );
        for (e, &v) in scalar.iter().zip(&row) {
            assert!(((*e as f64) - ((v - max) as f64).exp()).abs() <= 2.5e-7);
        }
    }

    #[test]
    fn exp_f32_poly_is_close_to_exp() {
        let mut worst = 0f64;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4;
            let exact = (x as f64).exp();
            worst = worst.max(((exp_f32_poly(x) as f64) - exact).abs() / exact);
        }
        assert!(worst <= 2.5e-7, "max relative error {worst}");
        assert_eq!(exp_f32_poly(0.0), 1.0);
        assert_eq!(exp_f32_poly(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_f32_poly(-100.0), 0.0);
        assert!(exp_f32_poly(88.0).is_finite() && exp_f32_poly(1e9) > 1e38);
    }

    #[test]
    fn linear_matches_candle_and_finite_differences() {
        let x = randn(&[2, 3, 4], 40);
        let w = randn(&[5, 4], 41);
        let b = randn(&[5], 42);
        let theirs = x
            .reshape((6, 4))
            .unwrap()
            .matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap()
            .reshape((2, 3, 5))
            .unwrap();
        assert_close(&linear(&x, &w, Some(&b)).unwrap(), &theirs, 1e-12);
        check_grads(&[x.clone(), w.clone(), b], |t| {
            linear(&t[0], &t[1], Some(&t[2])).unwrap()
        });
        check_grads(&[x, w.clone()], |t| linear(&t[0], &t[1], None).unwrap());
        // A strided input (a transpose of the leading dims).
        check_grads(&[randn(&[3, 2, 4], 43), w], |t| {
            linear(&t[0].transpose(0, 1).unwrap(), &t[1], None).unwrap()
        });
    }

    #[test]
    fn linear_f32_sums_the_bias_gradient_over_every_task() {
        // Enough rows for several GEMM and column-sum tasks.
        let f = |t: Tensor| t.to_dtype(DType::F32).unwrap();
        let x = Var::from_tensor(&f(randn(&[2100, 24], 44))).unwrap();
        let w = Var::from_tensor(&f(randn(&[16, 24], 45))).unwrap();
        let b = Var::from_tensor(&f(randn(&[16], 46))).unwrap();
        let y = linear(x.as_tensor(), w.as_tensor(), Some(b.as_tensor())).unwrap();
        let theirs = x
            .as_tensor()
            .matmul(&w.as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(b.as_tensor())
            .unwrap();
        assert_close(&y, &theirs, 1e-4);
        let r = f(randn(&[2100, 16], 47));
        let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let db = g.get(b.as_tensor()).unwrap();
        assert_close(db, &r.sum(0).unwrap(), 1e-3);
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

    #[test]
    fn batch_norm_rows_backward_matches_finite_differences() {
        // Columns normalised over 12 rows (4 x 3), with and without the ReLU.
        let x = randn(&[4, 3, 5], 22);
        let w = randn(&[5], 23);
        let b = randn(&[5], 24);
        for relu in [false, true] {
            check_grads(&[x.clone(), w.clone(), b.clone()], |t| {
                batch_norm_rows(&t[0], &t[1], &t[2], 1e-5, relu).unwrap()
            });
        }
        // A strided input (the transpose of a contiguous one).
        check_grads(&[randn(&[5, 12], 25), w, b], |t| {
            batch_norm_rows(&t[0].t().unwrap(), &t[1], &t[2], 1e-5, true).unwrap()
        });
    }

    #[test]
    fn batch_norm_rows_matches_candle_batch_norm_and_its_running_stats() {
        use candle_nn::{ModuleT, VarBuilder, VarMap};
        let x = randn(&[300, 6], 26).to_dtype(DType::F32).unwrap();
        let (w, b) = (
            randn(&[6], 27).to_dtype(DType::F32).unwrap(),
            randn(&[6], 28).to_dtype(DType::F32).unwrap(),
        );
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let bn = candle_nn::batch_norm(6, 1e-5, vb).unwrap();
        for (name, value) in [("weight", &w), ("bias", &b)] {
            map.data().lock().unwrap()[name].set(value).unwrap();
        }
        // candle's BatchNorm wants channels at dim 1: (300, 6) is (N, C) already.
        let theirs = bn.forward_t(&x, true).unwrap().relu().unwrap();
        let ours = batch_norm_rows(&x, &w, &b, 1e-5, true).unwrap();
        assert_close(&ours, &theirs, 1e-5);
        let m = column_moments(&x).unwrap();
        // candle's running mean after one step from 0 is 0.1 * mean; its variance update
        // uses the unbiased batch variance.
        let mean = (m.get(0).unwrap() * 0.1).unwrap();
        assert_close(&mean, bn.running_mean(), 1e-6);
        let var = ((m.get(1).unwrap() * (0.1 * 300.0 / 299.0)).unwrap() + 0.9).unwrap();
        assert_close(&var, bn.running_var(), 1e-5);
    }

    #[test]
    fn dropout_drops_a_share_p_and_its_backward_uses_the_same_mask() {
        let x =
            Var::from_tensor(&Tensor::ones((200, 100), DType::F32, &Device::Cpu).unwrap()).unwrap();
        let y = dropout_seeded(x.as_tensor(), 0.25, 99).unwrap();
        let v = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let dropped = v.iter().filter(|&&e| e == 0.0).count() as f64 / v.len() as f64;
        assert!((dropped - 0.25).abs() < 0.02, "dropped {dropped}");
        assert!(v.iter().all(|&e| e == 0.0 || (e - 1.0 / 0.75).abs() < 1e-6));
        // d(sum y)/dx is the mask times the scale: the forward's values exactly.
        let g = y.sum_all().unwrap().backward().unwrap();
        let gx = g.get(x.as_tensor()).unwrap();
        assert_close(gx, &y, 0.0);
        // The same seed gives the same mask, another seed another one.
        let again = dropout_seeded(x.as_tensor(), 0.25, 99).unwrap();
        assert_close(&again, &y, 0.0);
        let other = dropout_seeded(x.as_tensor(), 0.25, 100).unwrap();
        let diff = (other - &y).unwrap().abs().unwrap().sum_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() > 0.0);
        // Out of range is an error, not a NaN.
        assert!(dropout(x.as_tensor(), 1.0).is_err());
        assert!(dropout(x.as_tensor(), -0.1).is_err());
    }

    #[test]
    fn dropout_backward_matches_finite_differences() {
        check_grads(&[randn(&[6, 7], 29)], |t| {
            dropout_seeded(&t[0], 0.3, 5).unwrap()
        });
        check_grads(&[randn(&[7, 6], 30)], |t| {
            dropout_seeded(&t[0].t().unwrap(), 0.3, 6).unwrap()
        });
    }

    /// The composed reference: softmax(scale q k^T + mask) v with candle's own ops.
    fn attention_composed(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<&Tensor>,
        scale: f64,
    ) -> Tensor {
        let mut s = (q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap();
        if let Some(m) = mask {
            s = s.broadcast_add(m).unwrap();
        }
        candle_nn::ops::softmax(&s, D::Minus1)
            .unwrap()
            .matmul(v)
            .unwrap()
    }

    #[test]
    fn attention_matches_the_composed_ops_and_finite_differences() {
        // (batch 2, heads 3, 5 queries, 4 keys), head dim 6, value dim 7.
        let (q, k, v) = (
            randn(&[2, 3, 5, 6], 31),
            randn(&[2, 3, 4, 6], 32),
            randn(&[2, 3, 4, 7], 33),
        );
        let ours = attention(&q, &k, &v, None, 0.4, 0.0).unwrap();
        assert_eq!(ours.dims(), &[2, 3, 5, 7]);
        assert_close(&ours, &attention_composed(&q, &k, &v, None, 0.4), 1e-12);
        check_grads(&[q, k, v], |t| {
            attention(&t[0], &t[1], &t[2], None, 0.4, 0.0).unwrap()
        });
    }

    #[test]
    fn masked_attention_kernel_matches_finite_differences() {
        let mask = causal_mask_f64();
        let (q, k, v) = (
            randn(&[2, 6, 4], 34),
            randn(&[2, 6, 4], 35),
            randn(&[2, 6, 4], 36),
        );
        let ours = attention(&q, &k, &v, Some(&mask), 0.5, 0.0).unwrap();
        assert_close(
            &ours,
            &attention_composed(&q, &k, &v, Some(&mask), 0.5),
            1e-12,
        );
        let m = mask.clone();
        check_grads(&[q, k, v], move |t| {
            attention(&t[0], &t[1], &t[2], Some(&m), 0.5, 0.0).unwrap()
        });
    }

    #[test]
    fn attention_with_dropout_and_strided_inputs_matches_finite_differences() {
        // The same seed in every evaluation: the dropout mask is fixed, the map differentiable.
        let (q, k, v) = (
            randn(&[3, 5, 4], 37),
            randn(&[3, 5, 4], 38),
            randn(&[3, 5, 4], 39),
        );
        check_grads(&[q, k, v], |t| {
            attention_seeded(&t[0], &t[1], &t[2], None, 0.5, 0.3, 11).unwrap()
        });
        // Strided q (a transposed view) gives what its contiguous copy gives.
        let qt = randn(&[3, 4, 5], 40);
        let strided = qt.transpose(1, 2).unwrap();
        assert!(!strided.is_contiguous());
        let k = randn(&[3, 6, 4], 41);
        let v = randn(&[3, 6, 2], 42);
        let a = attention(&strided, &k, &v, None, 0.5, 0.0).unwrap();
        let b = attention(&strided.contiguous().unwrap(), &k, &v, None, 0.5, 0.0).unwrap();
        assert_close(&a, &b, 0.0);
        check_grads(&[qt, k, v], |t| {
            attention(&t[0].transpose(1, 2).unwrap(), &t[1], &t[2], None, 0.5, 0.0).unwrap()
        });
    }

    /// The heads split with candle's ops, as the ViT layer did before `attention_packed`.
    fn packed_by_candle(
        qkv: &Tensor,
        heads: usize,
        mask: Option<&Tensor>,
        p: f32,
        seed: u64,
    ) -> Tensor {
        let (b, l, c) = qkv.dims3().unwrap();
        let inner = c / 3;
        let part = |i: usize| {
            qkv.narrow(2, i * inner, inner)
                .unwrap()
                .reshape((b, l, heads, inner / heads))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        attention_seeded(&part(0), &part(1), &part(2), mask, 0.45, p, seed)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .contiguous()
            .unwrap()
            .reshape((b, l, inner))
            .unwrap()
    }

    /// q and k / v narrowed from kv with candle's ops, as the planner layer did before.
    fn shared_kv_by_candle(q: &Tensor, kv: &Tensor, heads: usize, p: f32, seed: u64) -> Tensor {
        let (b, l, c) = q.dims3().unwrap();
        let dh = c / heads;
        let k = kv.narrow(2, 0, dh).unwrap();
        let v = kv.narrow(2, dh, dh).unwrap();
        let q = q.reshape((b, l * heads, dh)).unwrap();
        attention_seeded(&q, &k, &v, None, 0.45, p, seed)
            .unwrap()
            .reshape((b, l, c))
            .unwrap()
    }

    /// The gradients of sum(f(x) * r) for every input, in order.
    fn grads_of(inputs: &[Tensor], f: impl Fn(&[Tensor]) -> Tensor) -> Vec<Tensor> {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let out = f(&ts);
        let r = randn(out.dims(), 9);
        let g = (out * r).unwrap().sum_all().unwrap().backward().unwrap();
        vars.iter()
            .map(|v| g.get(v.as_tensor()).unwrap().clone())
            .collect()
    }

    #[test]
    fn packed_attention_matches_the_split_heads_and_finite_differences() {
        // Batch 2, 6 positions (the block-causal mask of 3 steps x 2), 2 heads of 3.
        let mask = causal_mask_f64();
        let qkv = randn(&[2, 6, 18], 50);
        for (p, m) in [(0.0, None), (0.0, Some(&mask)), (0.3, Some(&mask))] {
            let ours = |t: &[Tensor]| attention_packed_seeded(&t[0], 2, m, 0.45, p, 12).unwrap();
            let theirs = |t: &[Tensor]| packed_by_candle(&t[0], 2, m, p, 12);
            let x = [qkv.clone()];
            assert_eq!(ours(&x).dims(), &[2, 6, 6]);
            assert_close(&ours(&x), &theirs(&x), 1e-12);
            assert_close(&grads_of(&x, ours)[0], &grads_of(&x, theirs)[0], 1e-12);
            check_grads(&x, ours);
        }
        // A strided input (a transpose of the leading dims) gives its contiguous copy's result.
        let t = randn(&[6, 2, 18], 51);
        check_grads(std::slice::from_ref(&t), |x| {
            attention_packed(&x[0].transpose(0, 1).unwrap(), 2, None, 0.45, 0.0).unwrap()
        });
        let strided = t.transpose(0, 1).unwrap();
        assert_close(
            &attention_packed(&strided, 2, None, 0.45, 0.0).unwrap(),
            &attention_packed(&strided.contiguous().unwrap(), 2, None, 0.45, 0.0).unwrap(),
            0.0,
        );
        // Shapes that are not q, k, v of the given heads are errors, not panics.
        assert!(attention_packed(&randn(&[2, 6, 17], 52), 2, None, 1.0, 0.0).is_err());
        assert!(attention_packed(&randn(&[2, 6, 18], 52), 0, None, 1.0, 0.0).is_err());
        assert!(attention_packed(&randn(&[6, 18], 52), 2, None, 1.0, 0.0).is_err());
        assert!(attention_packed(&randn(&[2, 5, 18], 52), 2, Some(&mask), 1.0, 0.0).is_err());
    }

    #[test]
    fn shared_kv_attention_matches_the_narrowed_heads_and_finite_differences() {
        // Batch 2, 5 positions, 3 query heads of 2 over one key/value head.
        let q = randn(&[2, 5, 6], 53);
        let kv = randn(&[2, 5, 4], 54);
        for p in [0.0, 0.3] {
            let ours =
                |t: &[Tensor]| attention_shared_kv_seeded(&t[0], &t[1], 3, 0.45, p, 13).unwrap();
            let theirs = |t: &[Tensor]| shared_kv_by_candle(&t[0], &t[1], 3, p, 13);
            let x = [q.clone(), kv.clone()];
            assert_eq!(ours(&x).dims(), &[2, 5, 6]);
            assert_close(&ours(&x), &theirs(&x), 1e-12);
            for (a, b) in grads_of(&x, ours).iter().zip(&grads_of(&x, theirs)) {
                assert_close(a, b, 1e-12);
            }
            check_grads(&x, ours);
        }
        // Strided q and kv (transposes of the leading dims).
        check_grads(&[randn(&[5, 2, 6], 55), randn(&[5, 2, 4], 56)], |t| {
            attention_shared_kv(
                &t[0].transpose(0, 1).unwrap(),
                &t[1].transpose(0, 1).unwrap(),
                3,
                0.45,
                0.0,
            )
            .unwrap()
        });
        // q that is not `heads` heads of kv's head size, or another batch, is an error.
        assert!(attention_shared_kv(&q, &randn(&[2, 5, 6], 57), 3, 1.0, 0.0).is_err());
        assert!(attention_shared_kv(&q, &randn(&[1, 5, 4], 57), 3, 1.0, 0.0).is_err());
        assert!(attention_shared_kv(&q, &kv, 2, 1.0, 0.0).is_err());
    }

    #[test]
    fn attention_dropout_zeroes_a_share_of_the_probabilities() {
        // With v = identity, the output rows are the (dropped, rescaled) probabilities.
        let n = 64;
        let q = Tensor::zeros((1, n, 4), DType::F32, &Device::Cpu).unwrap();
        let k = Tensor::zeros((1, n, 4), DType::F32, &Device::Cpu).unwrap();
        let v = Tensor::eye(n, DType::F32, &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        let y = attention_seeded(&q, &k, &v, None, 1.0, 0.25, 3).unwrap();
        let vals = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let zero = vals.iter().filter(|&&e| e == 0.0).count() as f64 / vals.len() as f64;
        assert!((zero - 0.25).abs() < 0.03, "dropped {zero}");
        let kept = 1.0 / n as f32 / 0.75;
        assert!(vals.iter().all(|&e| e == 0.0 || (e - kept).abs() < 1e-6));
        assert!(attention(&q, &k, &v, None, 1.0, 1.0).is_err());
    }

    #[test]
    fn f32_attention_matches_candle_at_policy_size() {
        // The policy's spatial layer: 4 groups of 193 tokens, head dim 32 (several rayon tasks).
        let q = randn(&[4, 193, 32], 43).to_dtype(DType::F32).unwrap();
        let k = randn(&[4, 193, 32], 44).to_dtype(DType::F32).unwrap();
        let v = randn(&[4, 193, 32], 45).to_dtype(DType::F32).unwrap();
        let ours = attention(&q, &k, &v, None, 0.177, 0.0).unwrap();
        assert_close(&ours, &attention_composed(&q, &k, &v, None, 0.177), 1e-5);
    }

    #[test]
    fn patch_embed_matches_the_unfolded_matmul_and_gives_the_weight_its_gradient() {
        // 3 frames of 3 x 8 x 12 in 4-pixel patches: 2 x 3 patches of 48 values each.
        let x = randn(&[3, 3, 8, 12], 46);
        let w = Var::from_tensor(&randn(&[5, 48], 47)).unwrap();
        let ours = patch_embed(&x, w.as_tensor(), 4, 0.5, -1.0).unwrap();
        let unfolded = x
            .affine(0.5, -1.0)
            .unwrap()
            .reshape((3, 3, 2, 4, 3, 4))
            .unwrap()
            .permute((0, 2, 4, 1, 3, 5))
            .unwrap()
            .contiguous()
            .unwrap()
            .reshape((18, 48))
            .unwrap();
        let theirs = unfolded
            .matmul(&w.as_tensor().t().unwrap())
            .unwrap()
            .reshape((3, 6, 5))
            .unwrap();
        assert_close(&ours, &theirs, 1e-12);
        // Rows of 8 and 16 patches (multiples of gemm's SIMD width: its path without packing),
        // in f32 as served.
        for wide in [32, 64] {
            let x = randn(&[2, 3, 8, wide], 52).to_dtype(DType::F32).unwrap();
            let wf = randn(&[16, 48], 53).to_dtype(DType::F32).unwrap();
            let per_row = wide / 4;
            let ours = patch_embed(&x, &wf, 4, 0.5, -1.0).unwrap();
            let theirs = x
                .affine(0.5, -1.0)
                .unwrap()
                .reshape((2, 3, 2, 4, per_row, 4))
                .unwrap()
                .permute((0, 2, 4, 1, 3, 5))
                .unwrap()
                .contiguous()
                .unwrap()
                .reshape((2 * 2 * per_row, 48))
                .unwrap()
                .matmul(&wf.t().unwrap())
                .unwrap()
                .reshape((2, 2 * per_row, 16))
                .unwrap();
            assert_close(&ours, &theirs, 1e-5);
        }
        check_grads(&[randn(&[5, 48], 48)], |t| {
            patch_embed(&x, &t[0], 4, 0.5, -1.0).unwrap()
        });
        // The frames, even a variable, get no gradient.
        let xv = Var::from_tensor(&x).unwrap();
        let g = patch_embed(xv.as_tensor(), w.as_tensor(), 4, 0.5, -1.0)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g.get(xv.as_tensor()).is_none());
        assert!(g.get(w.as_tensor()).is_some());
        // Frames that do not split into patches are refused.
        assert!(patch_embed(&randn(&[1, 3, 9, 12], 49), w.as_tensor(), 4, 1.0, 0.0).is_err());
    }

    #[test]
    fn conv_k7s2p3_matches_candle_conv2d_and_finite_differences() {
        // 2 images of 3 x 10 x 12 (odd and even sides exercise the padding), 4 output channels.
        let x = randn(&[2, 3, 10, 12], 50);
        let w = randn(&[4, 3, 7, 7], 51);
        let ours = conv_k7s2p3(&x, &w.reshape((4, 147)).unwrap(), 0.5).unwrap();
        let theirs = (x.conv2d(&w, 3, 2, 1, 1).unwrap() * 0.5)
            .unwrap()
            .flatten_from(2)
            .unwrap()
            .transpose(1, 2)
            .unwrap();
        assert_eq!(ours.dims(), theirs.dims());
        assert_close(&ours, &theirs, 1e-12);
        let x = randn(&[2, 3, 6, 5], 52);
        check_grads(&[randn(&[2, 147], 53)], |t| {
            conv_k7s2p3(&x, &t[0], 0.5).unwrap()
        });
        // The images, even a variable, get no gradient.
        let xv = Var::from_tensor(&x).unwrap();
        let wv = Var::from_tensor(&randn(&[2, 147], 54)).unwrap();
        let g = conv_k7s2p3(xv.as_tensor(), wv.as_tensor(), 1.0)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g.get(xv.as_tensor()).is_none());
        assert!(g.get(wv.as_tensor()).is_some());
    }

    #[test]
    fn parallel_gradient_sums_are_the_same_on_every_run() {
        // Many threads and inputs large enough to be split into many tasks: the column sums
        // of batch norm and layer norm and the conv's weight gradient must come out bit for
        // bit the same each time (rayon's reduce gave sums that followed the work stealing).
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap();
        let x = randn(&[64, 512, 6], 60).to_dtype(DType::F32).unwrap();
        let (w, b) = (randn(&[6], 61), randn(&[6], 62));
        let images = randn(&[24, 3, 16, 16], 63).to_dtype(DType::F32).unwrap();
        let run = || {
            let (wv, bv) = (Var::from_tensor(&w).unwrap(), Var::from_tensor(&b).unwrap());
            let (wf, bf) = (
                wv.as_tensor().to_dtype(DType::F32).unwrap(),
                bv.as_tensor().to_dtype(DType::F32).unwrap(),
            );
            let ck = Var::from_tensor(&randn(&[5, 147], 64).to_dtype(DType::F32).unwrap()).unwrap();
            let loss = (batch_norm_rows(&x, &wf, &bf, 1e-5, true)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                + layer_norm(&x, &wf, &bf, 1e-5)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                + conv_k7s2p3(&images, ck.as_tensor(), 1.0)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap())
            .unwrap();
            let g = loss.backward().unwrap();
            [wv.as_tensor(), bv.as_tensor(), ck.as_tensor()].map(|v| {
                g.get(v)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_vec1::<f64>()
                    .unwrap()
            })
        };
        let first = pool.install(run);
        for _ in 0..6 {
            assert_eq!(pool.install(run), first);
        }
    }

    #[test]
    fn inputs_strided_in_the_leading_dims_are_gathered_row_by_row() {
        // (4, 3, 6) with its leading dims swapped: rows of 6 stay contiguous, rows are not.
        let x = randn(&[4, 3, 6], 55).transpose(0, 1).unwrap();
        assert!(!x.is_contiguous());
        let c = x.contiguous().unwrap();
        assert_close(&softmax_last(&x).unwrap(), &softmax_last(&c).unwrap(), 0.0);
        // A narrow of the last dim: row stride 10, rows of 4.
        let y = randn(&[5, 10], 56).narrow(1, 3, 4).unwrap();
        assert!(!y.is_contiguous());
        let yc = y.contiguous().unwrap();
        assert_close(&gelu_erf(&y).unwrap(), &gelu_erf(&yc).unwrap(), 0.0);
        let (k, v) = (randn(&[3, 5, 6], 57), randn(&[3, 5, 2], 58));
        assert_close(
            &attention(&x, &k, &v, None, 0.3, 0.0).unwrap(),
            &attention(&c, &k, &v, None, 0.3, 0.0).unwrap(),
            0.0,
        );
    }
}
