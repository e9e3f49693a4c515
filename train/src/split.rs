//! Train / validation split by episode (never by frame: neighbouring frames are near copies).

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Indices of the training and validation episodes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Split {
    pub train: Vec<usize>,
    pub val: Vec<usize>,
}

/// Puts `ceil(fraction * n)` episodes (at least one when `n >= 2` and `fraction > 0`) into
/// validation, chosen by a seeded shuffle; both lists are sorted.
pub fn split_episodes(n: usize, fraction: f64, seed: u64) -> Split {
    let mut idx: Vec<usize> = (0..n).collect();
    let mut n_val = (fraction.clamp(0.0, 1.0) * n as f64).ceil() as usize;
    if fraction > 0.0 && n >= 2 {
        n_val = n_val.clamp(1, n - 1);
    } else {
        n_val = 0;
    }
    idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let mut val = idx[..n_val].to_vec();
    let mut train = idx[n_val..].to_vec();
    val.sort_unstable();
    train.sort_unstable();
    Split { train, val }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disjoint_complete_and_deterministic() {
        let s = split_episodes(20, 0.1, 5);
        assert_eq!(s.val.len(), 2);
        assert_eq!(s.train.len(), 18);
        let mut all = [s.train.clone(), s.val.clone()].concat();
        all.sort_unstable();
        assert_eq!(all, (0..20).collect::<Vec<_>>());
        assert_eq!(s, split_episodes(20, 0.1, 5));
    }

    #[test]
    fn small_sets_keep_one_training_episode() {
        assert_eq!(split_episodes(1, 0.5, 0).val.len(), 0);
        let s = split_episodes(2, 0.9, 0);
        assert_eq!((s.train.len(), s.val.len()), (1, 1));
        assert_eq!(split_episodes(5, 0.0, 0).val.len(), 0);
    }
}
