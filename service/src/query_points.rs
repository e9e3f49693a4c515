//! Query points per view with samtm-sampler: mask classes with the checkpoint's quotas on
//! external views, the grid on wrist views (and everywhere for ATM checkpoints). Sampling runs
//! on the client's label map at the client's resolution; points are normalised, so they hold
//! at the model's resolution too.

use samtm_sampler::{LabelMap, Sampler, SamplingMode, Scratch};
use samtm_shm_schemas::validate::StepRef;

/// Why no query points could be produced.
#[derive(Debug, thiserror::Error)]
pub enum QueryPointError {
    /// The checkpoint samples in masks and a view that needs them carried none.
    #[error("view {0} needs a segmentation map: this checkpoint samples query points in masks")]
    MasksRequired(usize),
    /// The label map or output size is wrong.
    #[error("view {0}: {1}")]
    Sample(usize, samtm_sampler::SampleError),
}

/// Checks that every view that samples in masks brought one (before the step is queued).
pub fn check_masks(sampler: &Sampler, step: &StepRef<'_>) -> Result<(), QueryPointError> {
    if sampler.config().mode != SamplingMode::Masks {
        return Ok(());
    }
    for (i, view) in step.views().enumerate() {
        if !sampler.config().uses_grid(view.role) && view.segmentation.is_none() {
            return Err(QueryPointError::MasksRequired(i));
        }
    }
    Ok(())
}

/// The per-episode sampling seed of view `view` at step `step`.
pub fn view_seed(seed: u64, step: u64, view: usize) -> u64 {
    samtm_sampler::derive_seed(seed, &[step, view as u64])
}

/// Writes views x points x 2 query points for `step` into `out_xy` (labels into `out_labels`).
pub fn sample(
    sampler: &Sampler,
    scratch: &mut Scratch,
    step: &StepRef<'_>,
    seed: u64,
    out_xy: &mut [f32],
    out_labels: &mut [u8],
) -> Result<(), QueryPointError> {
    let p = sampler.points_per_view();
    for (i, view) in step.views().enumerate() {
        let xy = out_xy.get_mut(i * 2 * p..(i + 1) * 2 * p);
        let labels = out_labels.get_mut(i * p..(i + 1) * p);
        let (Some(xy), Some(labels)) = (xy, labels) else {
            return Err(QueryPointError::Sample(
                i,
                samtm_sampler::SampleError::PointsLen {
                    got: out_xy.len(),
                    expected: (i + 1) * 2 * p,
                },
            ));
        };
        // Grid views ignore the map; give them an all-background map of their size.
        let (w, h) = (view.width as usize, view.height as usize);
        let map_data = match view.segmentation {
            Some(seg) => seg,
            None => view.rgb.get(..w * h).unwrap_or(view.rgb),
        };
        let map = LabelMap::new(map_data, w, h).map_err(|e| QueryPointError::Sample(i, e))?;
        let view_seed = view_seed(seed, step.header.step_index, i);
        sampler
            .sample_view(view.role, &map, view_seed, scratch, xy, labels)
            .map_err(|e| QueryPointError::Sample(i, e))?;
    }
    Ok(())
}
