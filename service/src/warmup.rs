//! Start-up warm-up: forward passes on a synthetic observation of the model's shape, so the
//! first client does not pay for lazy initialisation.

use samtm_shm_schemas::payload::{RequestLayout, TaskSpec, ViewSpec};
use samtm_shm_schemas::{validate, RequestHeader};

use crate::engine::{BatchOutput, Engine, EngineError, EngineInput};

/// Runs `runs` forward passes of batch size 1 on grey images with empty masks.
pub fn warm_up<E: Engine>(engine: &mut E, runs: usize) -> Result<(), EngineError> {
    let spec = engine.spec().clone();
    let views: Vec<ViewSpec> = spec
        .views
        .iter()
        .map(|&role| ViewSpec {
            role,
            width: 128,
            height: 128,
            has_segmentation: true,
        })
        .collect();
    let layout = RequestLayout::plan(&views, spec.proprio_dim, TaskSpec::None)
        .map_err(|e| EngineError::Input(e.to_string()))?;
    let mut header = RequestHeader::default();
    layout.fill_header(&mut header);
    let mut slice = vec![0u8; layout.total_len];
    for desc in &layout.views[..layout.num_views] {
        let at = desc.image_offset as usize;
        slice[at..at + 128 * 128 * 3].fill(128);
    }
    let step = validate::step(&header, &slice).map_err(|e| EngineError::Input(e.to_string()))?;
    let points = vec![0.5f32; spec.views.len() * spec.points_per_view * 2];
    let inputs = [EngineInput {
        step,
        query_points: &points,
    }];
    let mut out = BatchOutput::with_capacity(&spec, 1);
    for _ in 0..runs {
        let mut states = [E::State::default()];
        engine.run(&inputs, &mut states, &mut out)?;
    }
    Ok(())
}
