//! Mask bookkeeping: pixels grouped by label, and the per-class point allocation.

use crate::config::{ClassQuota, EmptyMaskRule};

/// Pixel indices grouped by label (a counting sort of the label map), reused across calls.
#[derive(Debug, Clone)]
pub(crate) struct PixelBuckets {
    /// `order[start[l]..start[l + 1]]` are the row-major indices of pixels with label `l`,
    /// in scan order.
    pub(crate) order: Vec<u32>,
    pub(crate) start: Vec<u32>,
}

impl PixelBuckets {
    pub(crate) fn new() -> Self {
        Self {
            order: Vec::new(),
            start: vec![0; 257],
        }
    }

    /// Regroups the pixels of `labels` (callers guarantee `labels.len() < 2^32`). Works on
    /// runs of equal labels: masks are contiguous regions, so a row of an object or of the
    /// background is one run, counted with one addition and written as one ascending range
    /// (a per-pixel counting sort spent its time on the counters' store-to-load latency).
    pub(crate) fn fill(&mut self, labels: &[u8]) {
        self.start.clear();
        self.start.resize(257, 0);
        for (l, run) in Runs::new(labels) {
            self.start[usize::from(l) + 1] += run.len() as u32;
        }
        for l in 0..256 {
            self.start[l + 1] += self.start[l];
        }
        // Only grown, never cleared: every slot of a non-background bucket is written below.
        self.order.resize(labels.len(), 0);
        let background = self.start[1];
        // `start[l]` doubles as the write cursor of bucket l; restored below. The background
        // (label 0, most of a real frame) is never sampled from: its bucket stays unfilled.
        for (l, run) in Runs::new(labels) {
            if l == 0 {
                continue;
            }
            let cursor = &mut self.start[usize::from(l)];
            let at = *cursor as usize;
            for (slot, i) in self.order[at..at + run.len()].iter_mut().zip(run.clone()) {
                *slot = i as u32;
            }
            *cursor += run.len() as u32;
        }
        // Cursors now point at each bucket's end = next bucket's start (bucket 0's did not
        // move: set it to its end); shift back.
        self.start[0] = background;
        for l in (1..257).rev() {
            self.start[l] = self.start[l - 1];
        }
        self.start[0] = 0;
    }

    pub(crate) fn len(&self, label: u8) -> u32 {
        let l = usize::from(label);
        self.start[l + 1] - self.start[l]
    }

    /// The pixels of class `label` in scan order (`label` >= 1: the background's bucket is
    /// counted but not filled).
    pub(crate) fn bucket_mut(&mut self, label: u8) -> &mut [u32] {
        let l = usize::from(label);
        let (a, b) = (self.start[l] as usize, self.start[l + 1] as usize);
        &mut self.order[a..b]
    }
}

/// The maximal runs of equal labels of a label map, in scan order: (label, index range).
struct Runs<'a> {
    labels: &'a [u8],
    at: usize,
}

impl<'a> Runs<'a> {
    fn new(labels: &'a [u8]) -> Self {
        Self { labels, at: 0 }
    }
}

impl Iterator for Runs<'_> {
    type Item = (u8, std::ops::Range<usize>);

    fn next(&mut self) -> Option<Self::Item> {
        let start = self.at;
        let &label = self.labels.get(start)?;
        // Eight labels at a time while they all equal this one, then one at a time.
        let word = u64::from_ne_bytes([label; 8]);
        let mut end = start + 1;
        while let Some(chunk) = self.labels.get(end..end + 8) {
            let mut w = [0u8; 8];
            w.copy_from_slice(chunk);
            if u64::from_ne_bytes(w) != word {
                break;
            }
            end += 8;
        }
        while self.labels.get(end) == Some(&label) {
            end += 1;
        }
        self.at = end;
        Some((label, start..end))
    }
}

/// How many mask points each quota class gets in this view, written to `alloc`
/// (one entry per quota). Returns false when no class can take points (the caller then
/// uses the grid); with [`EmptyMaskRule::Grid`] empty classes get 0 here and their slots are
/// filled with grid points by the caller.
pub(crate) fn allocate(
    quotas: &[ClassQuota],
    present: impl Fn(u8) -> bool,
    rule: EmptyMaskRule,
    alloc: &mut Vec<u32>,
    remainders: &mut Vec<(u64, usize)>,
) -> bool {
    alloc.clear();
    alloc.extend(
        quotas
            .iter()
            .map(|q| if present(q.label) { q.count } else { 0 }),
    );
    let present_sum: u64 = alloc.iter().map(|&c| u64::from(c)).sum();
    if present_sum == 0 {
        return false;
    }
    if rule == EmptyMaskRule::Grid {
        return true;
    }
    let total: u64 = quotas.iter().map(|q| u64::from(q.count)).sum();
    let missing = total - present_sum;
    if missing == 0 {
        return true;
    }
    // Largest remainder: floor shares first, then one extra point to the largest fractional
    // parts, ties to the earlier class.
    remainders.clear();
    let mut given = 0u64;
    for (i, a) in alloc.iter_mut().enumerate() {
        if *a == 0 {
            continue;
        }
        let num = missing * u64::from(*a);
        let share = num / present_sum;
        given += share;
        remainders.push((num % present_sum, i));
        *a += share as u32;
    }
    // Unstable sort: no allocation, and the index tie-break makes the order total anyway.
    remainders.sort_unstable_by(|x, y| y.0.cmp(&x.0).then(x.1.cmp(&y.1)));
    for &(_, i) in remainders.iter().take((missing - given) as usize) {
        alloc[i] += 1;
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q(label: u8, count: u32) -> ClassQuota {
        ClassQuota {
            name: format!("c{label}"),
            label,
            count,
        }
    }

    #[test]
    fn runs_cover_the_map_in_order() {
        let labels: Vec<u8> = [vec![3u8; 21], vec![0; 2], vec![3; 9], vec![1]].concat();
        let runs: Vec<_> = Runs::new(&labels).collect();
        assert_eq!(
            runs,
            vec![(3, 0..21), (0, 21..23), (3, 23..32), (1, 32..33)]
        );
        assert_eq!(Runs::new(&[]).count(), 0);
    }

    #[test]
    fn buckets_equal_a_per_pixel_counting_sort() {
        let labels: Vec<u8> = (0..5000u32).map(|i| ((i / 37 + i % 3) % 5) as u8).collect();
        let mut b = PixelBuckets::new();
        b.fill(&labels);
        b.fill(&labels[..4000]); // reused, shorter
        for l in 1..5u8 {
            let want: Vec<u32> = (0..4000u32).filter(|&i| labels[i as usize] == l).collect();
            assert_eq!(b.len(l) as usize, want.len());
            assert_eq!(b.bucket_mut(l), &want[..]);
        }
        assert_eq!(
            b.len(0) as usize,
            labels[..4000].iter().filter(|&&l| l == 0).count()
        );
    }

    #[test]
    fn buckets_group_pixels_in_scan_order() {
        let labels = [0u8, 2, 1, 2, 0, 2];
        let mut b = PixelBuckets::new();
        b.fill(&labels);
        assert_eq!(b.len(0), 2);
        assert_eq!(b.len(1), 1);
        assert_eq!(b.len(2), 3);
        assert_eq!(b.len(3), 0);
        assert_eq!(b.bucket_mut(2), &[1, 3, 5]);
        assert_eq!(b.bucket_mut(1), &[2]);
    }

    #[test]
    fn redistribution_is_proportional_and_keeps_the_total() {
        let quotas = [q(1, 16), q(2, 8), q(3, 8)];
        let mut alloc = Vec::new();
        let mut rem = Vec::new();
        // Tool absent: its 8 go 16:8 to gripper and cube -> 5.33 + 2.67 -> 5 + 3 by remainder.
        assert!(allocate(
            &quotas,
            |l| l != 2,
            EmptyMaskRule::Redistribute,
            &mut alloc,
            &mut rem
        ));
        assert_eq!(alloc, vec![21, 0, 11]);
        // Gripper absent: 16 go equally to tool and cube.
        assert!(allocate(
            &quotas,
            |l| l != 1,
            EmptyMaskRule::Redistribute,
            &mut alloc,
            &mut rem
        ));
        assert_eq!(alloc, vec![0, 16, 16]);
        // Nothing present: caller falls back to the grid.
        assert!(!allocate(
            &quotas,
            |_| false,
            EmptyMaskRule::Redistribute,
            &mut alloc,
            &mut rem
        ));
        // Grid rule leaves empty slots at zero.
        assert!(allocate(
            &quotas,
            |l| l == 3,
            EmptyMaskRule::Grid,
            &mut alloc,
            &mut rem
        ));
        assert_eq!(alloc, vec![0, 0, 8]);
    }
}
