//! The sampler: a validated config plus the per-view sampling routine.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::{EmptyMaskRule, PointDraw, SamplingConfig, ViewRole};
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
            let spread = self.config.draw == PointDraw::Spread;
            let offset = if spread {
                // Pixel indices fit u32, and so do their coordinates.
                let order = hilbert_order(w.max(h) as u32);
                bucket.sort_unstable_by_key(|&i| hilbert_index(order, i % w as u32, i / w as u32));
                rng.random::<f64>()
            } else {
                0.0
            };
            for j in 0..k {
                let pixel = if spread {
                    // Evenly spaced along the curve (with repeats when k > n).
                    let at = ((offset + j as f64) * n as f64 / k as f64) as usize;
                    bucket[at.min(n - 1)]
                } else if k <= n {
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

/// The smallest power of two >= `side` (the side of the Hilbert curve's square).
fn hilbert_order(side: u32) -> u32 {
    side.max(1).next_power_of_two()
}

/// Position of cell (x, y) along the Hilbert curve over an `n` x `n` square (`n` a power of
/// two): neighbours along the curve are neighbours in the square.
fn hilbert_index(n: u32, mut x: u32, mut y: u32) -> u64 {
    let mut d = 0u64;
    let mut s = n / 2;
    while s > 0 {
        let rx = u32::from(x & s != 0);
        let ry = u32::from(y & s != 0);
        d += u64::from(s) * u64::from(s) * u64::from((3 * rx) ^ ry);
        // Rotate the quadrant so the curve's sub-square starts where the last one ended.
        if ry == 0 {
            if rx == 1 {
                x = s - 1 - (x & (s - 1));
                y = s - 1 - (y & (s - 1));
            }
            std::mem::swap(&mut x, &mut y);
        }
        s /= 2;
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ClassQuota;

    #[test]
    fn the_hilbert_index_visits_every_cell_once_through_neighbours() {
        let n = 16u32;
        let mut cells: Vec<(u64, u32, u32)> = (0..n * n)
            .map(|i| (hilbert_index(n, i % n, i / n), i % n, i / n))
            .collect();
        cells.sort_unstable();
        for (i, w) in cells.windows(2).enumerate() {
            assert_eq!(w[0].0, i as u64, "indices 0..n^2 once each");
            let step = w[0].1.abs_diff(w[1].1) + w[0].2.abs_diff(w[1].2);
            assert_eq!(
                step, 1,
                "cells {:?} and {:?} are not neighbours",
                w[0], w[1]
            );
        }
    }

    /// The spread draw keeps the points' centroid near the mask's, much nearer than the
    /// uniform draw, on an L-shaped mask like PullCubeTool's tool (8 points).
    #[test]
    fn spread_points_keep_the_centroid_of_an_l_shaped_mask() {
        let (w, h) = (64usize, 64usize);
        let mut map = vec![0u8; w * h];
        for y in 10..50 {
            for x in 20..26 {
                map[y * w + x] = 2; // the handle
            }
        }
        for y in 44..50 {
            for x in 26..44 {
                map[y * w + x] = 2; // the hook
            }
        }
        let pixels: Vec<(f64, f64)> = (0..w * h)
            .filter(|&i| map[i] == 2)
            .map(|i| ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5))
            .collect();
        let centre = |pts: &[(f64, f64)]| {
            let n = pts.len() as f64;
            (
                pts.iter().map(|p| p.0).sum::<f64>() / n,
                pts.iter().map(|p| p.1).sum::<f64>() / n,
            )
        };
        let truth = centre(&pixels);
        let labels = LabelMap::new(&map, w, h).unwrap();
        let rms = |draw: PointDraw| {
            let sampler = Sampler::new(SamplingConfig {
                quotas: vec![ClassQuota {
                    name: "tool".into(),
                    label: 2,
                    count: 8,
                }],
                points_per_view: 8,
                grid_roles: Vec::new(),
                draw,
                ..SamplingConfig::pull_cube_tool()
            })
            .unwrap();
            let mut sq = 0.0;
            for seed in 0..200 {
                let (xy, lab) = sampler
                    .sample_view_vec(ViewRole::External, &labels, seed)
                    .unwrap();
                assert!(lab.iter().all(|&l| l == 2));
                let pts: Vec<(f64, f64)> = xy
                    .iter()
                    .map(|p| (f64::from(p[0]) * w as f64, f64::from(p[1]) * h as f64))
                    .collect();
                assert!(pts
                    .iter()
                    .all(|p| map[p.1 as usize * w + p.0 as usize] == 2));
                let c = centre(&pts);
                sq += (c.0 - truth.0).powi(2) + (c.1 - truth.1).powi(2);
            }
            (sq / 200.0).sqrt()
        };
        let (uniform, spread) = (rms(PointDraw::Uniform), rms(PointDraw::Spread));
        assert!(
            spread < 0.5 * uniform,
            "centroid RMS error: spread {spread:.2} px, uniform {uniform:.2} px"
        );
    }
}
