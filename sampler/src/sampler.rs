//! The sampler: a validated config plus the per-view sampling routine.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::{EmptyMaskRule, SamplingConfig, ViewRole};
use crate::error::{ConfigError, SampleError};
use crate::grid::{write_double_grid, write_grid_range};
use crate::labels::LabelMap;
use crate::masks::{allocate, PixelBuckets};

/// The label reported for grid points (they belong to no class).
pub const GRID_LABEL: u8 = 0;

/// Reusable buffers for [`Sampler::sample_view`]; after the first call on a given image size,
/// calls do not allocate.
#[derive(Debug, Clone)]
pub struct Scratch {
    buckets: PixelBuckets,
    alloc: Vec<u32>,
    remainders: Vec<(u64, usize)>,
}

impl Default for Scratch {
    fn default() -> Self {
        Self::new()
    }
}

impl Scratch {
    /// Empty buffers; they grow on first use.
    pub fn new() -> Self {
        Self {
            buckets: PixelBuckets::new(),
            alloc: Vec::new(),
            remainders: Vec::new(),
        }
    }
}

/// Where a view's points came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleSummary {
    /// The view's role (or the mode) uses the grid.
    Grid,
    /// Mask points; `empty_classes` quota classes had an empty mask (their points were
    /// redistributed or replaced by grid points, per the empty-mask rule).
    Masks { empty_classes: u32 },
    /// No quota class was present: the whole view fell back to the grid.
    GridFallback,
}

/// A validated [`SamplingConfig`].
#[derive(Debug, Clone)]
pub struct Sampler {
    config: SamplingConfig,
}

impl Sampler {
    /// Validates `config`.
    pub fn new(config: SamplingConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The config.
    pub fn config(&self) -> &SamplingConfig {
        &self.config
    }

    /// Points per view (`P`).
    pub fn points_per_view(&self) -> usize {
        self.config.points_per_view as usize
    }

    /// Samples `P` query points for one view.
    ///
    /// Writes interleaved normalised `(x, y)` pixel-centre coordinates to `out_xy` (`2 P`
    /// floats) and each point's class label to `out_labels` (`P`, [`GRID_LABEL`] for grid
    /// points). Points are grouped by class in quota order. The result depends only on the
    /// config, `role`, `labels` and `seed`.
    pub fn sample_view(
        &self,
        role: ViewRole,
        labels: &LabelMap<'_>,
        seed: u64,
        scratch: &mut Scratch,
        out_xy: &mut [f32],
        out_labels: &mut [u8],
    ) -> Result<SampleSummary, SampleError> {
        let p = self.points_per_view();
        if out_xy.len() != 2 * p {
            return Err(SampleError::PointsLen {
                got: out_xy.len(),
                expected: 2 * p,
            });
        }
        if out_labels.len() != p {
            return Err(SampleError::LabelsLen {
                got: out_labels.len(),
                expected: p,
            });
        }
        if self.config.uses_grid(role) {
            write_double_grid(out_xy);
            out_labels.fill(GRID_LABEL);
            return Ok(SampleSummary::Grid);
        }

        let Scratch {
            buckets,
            alloc,
            remainders,
        } = scratch;
        buckets.fill(labels.data());
        let min = self.config.min_mask_pixels;
        let present = |l: u8| buckets.len(l) >= min;
        let quotas = &self.config.quotas;
        let empty_classes = quotas.iter().filter(|q| !present(q.label)).count() as u32;
        if !allocate(quotas, present, self.config.empty_mask, alloc, remainders) {
            write_double_grid(out_xy);
            out_labels.fill(GRID_LABEL);
            return Ok(SampleSummary::GridFallback);
        }

        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (w, h) = (labels.width(), labels.height());
        let mut slot = 0usize;
        for (q, &k) in quotas.iter().zip(alloc.iter()) {
            let k = k as usize;
            if k == 0 {
                if self.config.empty_mask == EmptyMaskRule::Grid && q.count > 0 {
                    // Empty class under the grid rule: its own slots take the grid's points.
                    let n = q.count as usize;
                    write_grid_range(&mut out_xy[2 * slot..2 * (slot + n)], p, slot);
                    out_labels[slot..slot + n].fill(GRID_LABEL);
                    slot += n;
                }
                continue;
            }
            let bucket = buckets.bucket_mut(q.label);
            let n = bucket.len();
            for j in 0..k {
                let pixel = if k <= n {
                    // Partial Fisher-Yates: distinct pixels while the mask has enough.
                    let r = j + rng.random_range(0..(n - j) as u32) as usize;
                    bucket.swap(j, r);
                    bucket[j]
                } else {
                    // Fewer pixels than points: draw with replacement.
                    bucket[rng.random_range(0..n as u32) as usize]
                } as usize;
                let (col, row) = (pixel % w, pixel / w);
                out_xy[2 * slot] = (col as f32 + 0.5) / w as f32;
                out_xy[2 * slot + 1] = (row as f32 + 0.5) / h as f32;
                out_labels[slot] = q.label;
                slot += 1;
            }
        }
        Ok(SampleSummary::Masks { empty_classes })
    }

    /// Convenience wrapper that allocates its outputs: `(points, labels)`.
    pub fn sample_view_vec(
        &self,
        role: ViewRole,
        labels: &LabelMap<'_>,
        seed: u64,
    ) -> Result<(Vec<[f32; 2]>, Vec<u8>), SampleError> {
        let p = self.points_per_view();
        let mut xy = vec![0.0f32; 2 * p];
        let mut lab = vec![0u8; p];
        self.sample_view(role, labels, seed, &mut Scratch::new(), &mut xy, &mut lab)?;
        Ok((xy.chunks_exact(2).map(|c| [c[0], c[1]]).collect(), lab))
    }
}
