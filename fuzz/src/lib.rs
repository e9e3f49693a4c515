//! The service's request decoding path as one function, for the fuzz target and the proptest
//! suite (`tests/tests/reliability_bad_input.rs` includes this file as a module).
//!
//! `Decoder::decode` runs, in the service's order, `validate::kind`, `validate::step`, the
//! checks of the request against the model's shape (views, roles, proprio length, masks) and
//! query-point sampling on the client's label maps with the checkpoint's sampler. Every refusal
//! is a typed [`Refusal`] with its wire [`Status`]. What it accepts is checked against the
//! protocol's invariants; a broken invariant panics (a finding), as does any panic inside the
//! code under test.

use samtm_sampler::{
    LabelMap, SampleError, Sampler, SamplingConfig, SamplingMode, Scratch, GRID_LABEL,
};
use samtm_shm_schemas::validate::{self, StepRef, ValidationError};
use samtm_shm_schemas::{
    RequestHeader, RequestKind, Status, ViewDesc, ViewRole, MAX_PROPRIO, MAX_VIEWS,
};

/// Size of the request header on the wire.
pub const HEADER_LEN: usize = std::mem::size_of::<RequestHeader>();

/// Why a request was refused, typed.
#[derive(Debug, PartialEq)]
pub enum Refusal {
    /// Header or slice broke the protocol.
    Validation(ValidationError),
    /// The number of views differs from the model's.
    ViewCount {
        /// Sent.
        got: usize,
        /// The model's.
        want: usize,
    },
    /// A view's role differs from the model's.
    Role(usize),
    /// The proprio length differs from the model's.
    Proprio {
        /// Sent.
        got: usize,
        /// The model's.
        want: usize,
    },
    /// A view that samples in masks came without one.
    MasksRequired(usize),
    /// The sampler refused a label map.
    Sample(usize, SampleError),
}

impl Refusal {
    /// The status the service answers with.
    pub fn status(&self) -> Status {
        match self {
            Self::Validation(e) => e.status(),
            Self::MasksRequired(_) => Status::MasksRequired,
            _ => Status::InvalidInput,
        }
    }
}

/// What an accepted request was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accepted {
    /// A health query or a session end (no payload).
    Control(RequestKind),
    /// A step whose query points were sampled: how many points landed in masks.
    Step {
        /// Points drawn from a class mask (the rest are grid points).
        mask_points: usize,
    },
}

/// The model shape and sampler of a checkpoint, and scratch space for sampling.
#[derive(Debug)]
pub struct Decoder {
    views: Vec<ViewRole>,
    proprio_dim: usize,
    sampler: Sampler,
    scratch: Scratch,
    xy: Vec<f32>,
    labels: Vec<u8>,
}

impl Decoder {
    /// The shape of the `samtm-small` test checkpoint: external + wrist view, 9 proprio values,
    /// PullCubeTool quotas (labels 1, 2, 3), grid on the wrist view.
    pub fn pull_cube_tool() -> Self {
        Self::new(
            vec![ViewRole::External, ViewRole::Wrist],
            9,
            SamplingConfig::pull_cube_tool(),
        )
    }

    /// A decoder for any shape; panics on an invalid sampling config (a harness bug).
    pub fn new(views: Vec<ViewRole>, proprio_dim: usize, sampling: SamplingConfig) -> Self {
        let points = sampling.points_per_view as usize;
        let sampler = Sampler::new(sampling).expect("harness: valid sampling config");
        Self {
            views,
            proprio_dim,
            sampler,
            scratch: Scratch::new(),
            xy: vec![0.0; points * 2],
            labels: vec![0; points],
        }
    }

    /// Labels the sampler has quotas for.
    pub fn known_labels(&self) -> Vec<u8> {
        self.sampler
            .config()
            .quotas
            .iter()
            .map(|q| q.label)
            .collect()
    }

    /// Decodes one request like the service does; panics only on a broken invariant.
    pub fn decode(&mut self, header: &RequestHeader, slice: &[u8]) -> Result<Accepted, Refusal> {
        match validate::kind(header).map_err(Refusal::Validation)? {
            RequestKind::Step => {}
            other => return Ok(Accepted::Control(other)),
        }
        let step = validate::step(header, slice).map_err(Refusal::Validation)?;
        check_borrows(&step, slice);
        self.fits_model(&step)?;
        self.sample(&step)
    }

    fn fits_model(&self, step: &StepRef<'_>) -> Result<(), Refusal> {
        if step.num_views != self.views.len() {
            return Err(Refusal::ViewCount {
                got: step.num_views,
                want: self.views.len(),
            });
        }
        for (i, (view, role)) in step.views().zip(&self.views).enumerate() {
            if view.role != *role {
                return Err(Refusal::Role(i));
            }
        }
        if step.proprio_len() != self.proprio_dim {
            return Err(Refusal::Proprio {
                got: step.proprio_len(),
                want: self.proprio_dim,
            });
        }
        let config = self.sampler.config();
        if config.mode == SamplingMode::Masks {
            for (i, view) in step.views().enumerate() {
                if !config.uses_grid(view.role) && view.segmentation.is_none() {
                    return Err(Refusal::MasksRequired(i));
                }
            }
        }
        Ok(())
    }

    fn sample(&mut self, step: &StepRef<'_>) -> Result<Accepted, Refusal> {
        let known = self.known_labels();
        let mut mask_points = 0;
        for (i, view) in step.views().enumerate() {
            let (w, h) = (view.width as usize, view.height as usize);
            // As the service: grid views get an all-background map of their size.
            let data = view.segmentation.unwrap_or(&view.rgb[..w * h]);
            let map = LabelMap::new(data, w, h).map_err(|e| Refusal::Sample(i, e))?;
            self.sampler
                .sample_view(
                    view.role,
                    &map,
                    i as u64,
                    &mut self.scratch,
                    &mut self.xy,
                    &mut self.labels,
                )
                .map_err(|e| Refusal::Sample(i, e))?;
            for (xy, &label) in self.xy.chunks_exact(2).zip(&self.labels) {
                let (x, y) = (xy[0], xy[1]);
                assert!(
                    x > 0.0 && x < 1.0 && y > 0.0 && y < 1.0,
                    "query point ({x}, {y}) outside view {i}"
                );
                if label == GRID_LABEL {
                    continue;
                }
                assert!(
                    known.contains(&label),
                    "point labelled {label}, not a class of the checkpoint"
                );
                let (col, row) = ((x * w as f32) as usize, (y * h as f32) as usize);
                let seg = view.segmentation.expect("mask points need a mask");
                assert_eq!(
                    seg[row * w + col],
                    label,
                    "point ({col}, {row}) of view {i} is not on its class"
                );
                mask_points += 1;
            }
        }
        Ok(Accepted::Step { mask_points })
    }
}

/// Every accepted part must lie inside the request's slice, with the size its header names.
fn check_borrows(step: &StepRef<'_>, slice: &[u8]) {
    let inside = |part: &[u8]| {
        let (start, end) = (
            slice.as_ptr() as usize,
            slice.as_ptr() as usize + slice.len(),
        );
        let p = part.as_ptr() as usize;
        part.is_empty() || (p >= start && p + part.len() <= end)
    };
    assert!(step.num_views >= 1 && step.num_views <= MAX_VIEWS);
    for view in step.views() {
        let pixels = view.width as usize * view.height as usize;
        assert!(
            inside(view.rgb) && view.rgb.len() == pixels * 3,
            "image outside the slice"
        );
        if let Some(seg) = view.segmentation {
            assert!(
                inside(seg) && seg.len() == pixels,
                "segmentation outside the slice"
            );
        }
    }
    assert!(inside(step.proprio) && step.proprio_len() <= MAX_PROPRIO);
    assert!(
        (0..step.proprio_len()).all(|i| step.proprio_at(i).is_finite()),
        "non-finite proprio accepted"
    );
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut v = [0u8; 4];
    if let Some(s) = b.get(at..at + 4) {
        v.copy_from_slice(s);
    }
    u32::from_le_bytes(v)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from(u32_at(b, at)) | u64::from(u32_at(b, at + 4)) << 32
}

/// Reads a request header field by field from the first `HEADER_LEN` bytes (missing bytes are
/// zero) and returns it with the rest as the slice: the wire image of a request.
pub fn header_from_bytes(data: &[u8]) -> (RequestHeader, &[u8]) {
    let b = data.get(..HEADER_LEN).unwrap_or(data);
    let mut views = [ViewDesc::default(); MAX_VIEWS];
    for (i, v) in views.iter_mut().enumerate() {
        let at = 96 + i * 24;
        *v = ViewDesc {
            role: u32_at(b, at),
            width: u32_at(b, at + 4),
            height: u32_at(b, at + 8),
            image_offset: u32_at(b, at + 12),
            seg_offset: u32_at(b, at + 16),
            reserved: u32_at(b, at + 20),
        };
    }
    let header = RequestHeader {
        protocol_version: u32_at(b, 0),
        kind: u32_at(b, 4),
        flags: u32_at(b, 8),
        num_views: u32_at(b, 12),
        session_id: u64_at(b, 16),
        episode_id: u64_at(b, 24),
        step_index: u64_at(b, 32),
        listener_id: [u64_at(b, 40), u64_at(b, 48)],
        seed: u64_at(b, 56),
        proprio_offset: u32_at(b, 64),
        proprio_len: u32_at(b, 68),
        task_kind: u32_at(b, 72),
        task_offset: u32_at(b, 76),
        task_len: u32_at(b, 80),
        override_chunk: u32_at(b, 84),
        override_period: u32_at(b, 88),
        override_decay: f32::from_bits(u32_at(b, 92)),
        views,
        model: std::array::from_fn(|i| b.get(192 + i).copied().unwrap_or(0)),
    };
    (header, data.get(HEADER_LEN..).unwrap_or(&[]))
}
