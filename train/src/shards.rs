//! One optimiser step's batch as shards computed side by side.
//!
//! A step's batch is split along its first dimension into near-equal row ranges; each shard
//! runs its own forward and backward pass on a thread of the rayon pool (inside
//! [`samtm_models::shard::in_shard`], which gives it its own dropout stream and leaves the
//! BatchNorm running statistics to shard 0), and the optimiser sums the shards' gradients.
//! Each shard's loss is scaled by the task so that the shards' losses add up to the whole
//! batch's loss, so the summed gradient is the whole batch's gradient (up to the BatchNorms'
//! batch statistics, which are per shard, as in data-parallel training without synchronised
//! BatchNorm).
//!
//! Why: candle's element-wise ops, its backward bookkeeping (a zeroed buffer and an add per
//! node) and the allocations run on the calling thread, so one graph on two threads keeps one
//! of them idle for much of the step; two half-size graphs keep both busy
//! (docs/performance.md, session 20).

use std::ops::Range;

use candle_core::backprop::GradStore;
use candle_core::Tensor;
use rayon::prelude::*;

use crate::error::TrainError;
use crate::train_loop::BatchLoss;

/// `rows` split into `shards` contiguous ranges whose sizes differ by at most one (never an
/// empty range: fewer ranges when there are fewer rows than shards).
pub fn split_rows(rows: usize, shards: usize) -> Vec<Range<usize>> {
    let n = shards.clamp(1, rows.max(1));
    let (base, extra) = (rows / n, rows % n);
    let mut start = 0;
    (0..n)
        .map(|i| {
            let len = base + usize::from(i < extra);
            let r = start..start + len;
            start += len;
            r
        })
        .collect()
}

/// The number of shards for `requested` (0: one per thread of the compute pool).
pub fn resolve(requested: usize) -> usize {
    if requested == 0 {
        rayon::current_num_threads().max(1)
    } else {
        requested
    }
}

/// The shards' losses added up (total, named parts, samples) and their gradient stores.
#[derive(Debug)]
pub struct ShardedStep {
    pub loss: f64,
    pub parts: Vec<(&'static str, f64)>,
    pub samples: usize,
    pub grads: Vec<GradStore>,
}

/// Runs `loss_of(rows)` and its backward pass for each range of `ranges` side by side, shard i
/// with dropout seed `mix(seed, i)`. A single range runs on the calling thread.
/// Only the gradients of `vars` are kept; the graph and every other gradient are dropped on
/// the shard's own thread (freed where they were allocated: the allocator's cross-thread frees
/// made two shards slower than one graph).
pub fn run<F>(
    ranges: &[Range<usize>],
    seed: u64,
    vars: &[Tensor],
    loss_of: F,
) -> Result<ShardedStep, TrainError>
where
    F: Fn(Range<usize>) -> Result<BatchLoss, TrainError> + Sync,
{
    type Outcome = (Vec<(&'static str, f64)>, usize, f64, GradStore);
    let one = |i: usize, rows: Range<usize>| -> Result<Outcome, TrainError> {
        let shard_seed = seed ^ (i as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        samtm_models::shard::in_shard(i, shard_seed, || {
            let batch = loss_of(rows)?;
            let total = f64::from(batch.loss.to_scalar::<f32>()?);
            let mut all = batch.loss.backward()?;
            let mut grads = GradStore::default();
            for v in vars {
                if let Some(g) = all.remove(v) {
                    grads.insert(v, g);
                }
            }
            drop(all);
            Ok((batch.parts, batch.samples, total, grads))
        })
    };
    let results: Vec<_> = if ranges.len() == 1 {
        vec![one(0, ranges[0].clone())?]
    } else {
        ranges
            .par_iter()
            .enumerate()
            .map(|(i, r)| one(i, r.clone()))
            .collect::<Result<_, _>>()?
    };
    let mut step = ShardedStep {
        loss: 0.0,
        parts: Vec::new(),
        samples: 0,
        grads: Vec::with_capacity(results.len()),
    };
    for (parts, samples, total, grads) in results {
        step.loss += total;
        step.samples += samples;
        if step.parts.is_empty() {
            step.parts = parts;
        } else {
            for (acc, (name, v)) in step.parts.iter_mut().zip(parts) {
                debug_assert_eq!(acc.0, name);
                acc.1 += v;
            }
        }
        step.grads.push(grads);
    }
    Ok(step)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn rows_split_into_near_equal_ranges_covering_the_batch() {
        assert_eq!(split_rows(32, 2), vec![0..16, 16..32]);
        assert_eq!(split_rows(7, 3), vec![0..3, 3..5, 5..7]);
        assert_eq!(split_rows(2, 4), vec![0..1, 1..2]);
        assert_eq!(split_rows(5, 0), vec![0..5]);
        assert_eq!(split_rows(0, 2), vec![0..0]);
    }

    /// The summed gradient of shards whose losses add up is the whole batch's gradient.
    #[test]
    fn shard_gradients_sum_to_the_whole_batch_gradient() -> Result<(), TrainError> {
        let dev = Device::Cpu;
        let w = Var::from_slice(&[0.5f32, -1.0, 2.0], 3, &dev)?;
        let xs: Vec<f32> = (0..21).map(|i| (i as f32 * 0.37).sin()).collect();
        let x = Tensor::from_slice(&xs, (7, 3), &dev)?;
        // loss = sum over rows of (x_r . w)^2 / 7: each shard's part is already scaled.
        let loss_of = |rows: Range<usize>| -> Result<BatchLoss, TrainError> {
            let part = x.narrow(0, rows.start, rows.len())?;
            let y = part.broadcast_mul(w.as_tensor())?.sum(1)?;
            let loss = (y.sqr()?.sum_all()? / 7.0)?;
            Ok(BatchLoss {
                parts: vec![("sq", f64::from(loss.to_scalar::<f32>()?))],
                loss,
                samples: rows.len(),
            })
        };
        let vars = [w.as_tensor().clone()];
        let whole = run(&split_rows(7, 1), 1, &vars, loss_of)?;
        let sharded = run(&split_rows(7, 3), 1, &vars, loss_of)?;
        assert_eq!(sharded.grads.len(), 3);
        assert_eq!(sharded.samples, 7);
        assert!((whole.loss - sharded.loss).abs() < 1e-5);
        assert!((whole.parts[0].1 - sharded.parts[0].1).abs() < 1e-5);
        let g = |s: &GradStore| -> Result<Vec<f32>, TrainError> {
            Ok(s.get(w.as_tensor())
                .ok_or_else(|| TrainError::Config("no gradient".into()))?
                .to_vec1::<f32>()?)
        };
        let expect = g(&whole.grads[0])?;
        let mut sum = vec![0f32; 3];
        for s in &sharded.grads {
            for (acc, v) in sum.iter_mut().zip(g(s)?) {
                *acc += v;
            }
        }
        for (a, b) in expect.iter().zip(&sum) {
            assert!((a - b).abs() < 1e-5, "{expect:?} vs {sum:?}");
        }
        Ok(())
    }
}
