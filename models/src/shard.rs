//! Which shard of a training batch this thread computes.
//!
//! samtm-train can run one optimiser step's batch as several shards side by side, each its own
//! forward and backward on its own thread, the gradients summed afterwards (data parallelism
//! inside one step: candle's element-wise ops and the graph's bookkeeping are serial, so two
//! half batches on two threads are faster than one batch whose GEMMs alone are split). Two
//! things in the networks would depend on which thread ran first; the shard context fixes them:
//! - dropout draws its masks from the shard's own seed stream, not the process-wide counter,
//!   so a step's masks are the same whatever the scheduling;
//! - only the first shard updates the BatchNorms' running statistics (two shards writing them
//!   at once would lose one update at random).
//!
//! Outside [`in_shard`] nothing changes (inference, single-shard training, tests).

use std::cell::Cell;

#[derive(Clone, Copy, Debug)]
struct ShardStream {
    index: usize,
    seed: u64,
    dropout_calls: u64,
}

thread_local! {
    static SHARD: Cell<Option<ShardStream>> = const { Cell::new(None) };
}

/// Runs `f` as shard `index` of a batch, its dropout masks drawn from `seed`. The context is
/// restored afterwards, so a shard that the thread pool runs nested inside another one's wait
/// leaves the outer one's context as it was.
pub fn in_shard<R>(index: usize, seed: u64, f: impl FnOnce() -> R) -> R {
    let outer = SHARD.with(|s| {
        s.replace(Some(ShardStream {
            index,
            seed,
            dropout_calls: 0,
        }))
    });
    let r = f();
    SHARD.with(|s| s.set(outer));
    r
}

/// The next dropout seed of this thread's shard, `None` outside a shard.
pub(crate) fn next_dropout_seed() -> Option<u64> {
    SHARD.with(|s| {
        let mut stream = s.get()?;
        let call = stream.dropout_calls;
        stream.dropout_calls += 1;
        s.set(Some(stream));
        Some(crate::kernels::mix64(
            stream.seed ^ call.wrapping_mul(0x9e37_79b9_7f4a_7c15),
        ))
    })
}

/// Whether this thread's forward pass updates running statistics: outside a shard, or in the
/// first one.
pub(crate) fn updates_running_stats() -> bool {
    SHARD.with(|s| s.get().is_none_or(|stream| stream.index == 0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropout_seeds_follow_the_shard_and_nesting_restores_the_outer_stream() {
        assert_eq!(next_dropout_seed(), None);
        assert!(updates_running_stats());
        let (a, nested, b) = in_shard(0, 7, || {
            let a = next_dropout_seed();
            let nested = in_shard(1, 7, || (next_dropout_seed(), updates_running_stats()));
            (a, nested, next_dropout_seed())
        });
        let again = in_shard(0, 7, || [next_dropout_seed(), next_dropout_seed()]);
        assert_eq!([a, b], again, "the outer stream went on where it was");
        assert_eq!(nested.0, a, "a fresh shard starts its own stream at call 0");
        assert!(!nested.1, "only shard 0 updates running statistics");
        assert_ne!(
            a,
            in_shard(0, 8, next_dropout_seed),
            "another seed, other masks"
        );
        assert_eq!(next_dropout_seed(), None);
    }
}
