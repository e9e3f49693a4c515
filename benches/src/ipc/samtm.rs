//! The samtm service path over iceoryx2: `Server<ChecksumEngine>` in a thread (the real
//! serving loop, query-point sampling included), the real client.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use samtm_client::{
    Client, ClientConfig, ClientWait, EpisodeOptions, Observation, StepResult, StepShape, TaskSpec,
    View,
};
use samtm_sampler::SamplingConfig;
use samtm_service::{
    BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings, NoState, NoopEngine,
    Server, ServiceConfig, WaitMode,
};
use samtm_shm_schemas::ViewRole;

use super::{checksum, checksum_f32, Figures, Mode, Payload, PROPRIO};

/// The bench's model: the no-op engine's chunk, whose first value is replaced by the checksum
/// of every byte of the request (each view's image and labels, then the proprio), so the
/// service reads the whole payload as a model would, and the client can check it did.
struct ChecksumEngine {
    inner: NoopEngine,
}

impl Engine for ChecksumEngine {
    type State = NoState;

    fn spec(&self) -> &EngineSpec {
        self.inner.spec()
    }

    fn run(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [NoState],
        out: &mut BatchOutput,
    ) -> Result<EngineTimings, EngineError> {
        let timings = self.inner.run(inputs, states, out)?;
        let per_chunk = self.inner.spec().chunk * self.inner.spec().action_dim;
        for (b, input) in inputs.iter().enumerate() {
            let mut sum = checksum(input.step.proprio);
            for view in input.step.views() {
                sum = sum.wrapping_add(checksum(view.rgb));
                sum = sum.wrapping_add(view.segmentation.map_or(0, checksum));
            }
            if let Some(v) = out.chunks.get_mut(b * per_chunk) {
                *v = checksum_f32(sum);
            }
        }
        Ok(timings)
    }
}

/// Observation buffers of a payload.
pub struct ObsBuffers {
    rgb: Vec<Vec<u8>>,
    seg: Vec<Option<Vec<u8>>>,
    dims: Vec<(u32, u32)>,
    /// Proprio values.
    pub proprio: Vec<f32>,
}

impl ObsBuffers {
    /// Deterministic content for `payload`.
    pub fn new(payload: Payload) -> Self {
        let mut rgb = Vec::new();
        let mut seg = Vec::new();
        let mut dims = Vec::new();
        for (i, &(w, h, s)) in payload.views().iter().enumerate() {
            let px = (w * h) as usize;
            rgb.push((0..px * 3).map(|j| (j * 7 + i) as u8).collect());
            seg.push(s.then(|| (0..px).map(|j| ((j / 97) % 4) as u8).collect()));
            dims.push((w, h));
        }
        Self {
            rgb,
            seg,
            dims,
            proprio: (0..PROPRIO).map(|i| i as f32 * 0.1).collect(),
        }
    }

    /// A step observation of `views` (from `views()`) with these buffers' proprio, no task,
    /// no tracks.
    pub fn observation<'a>(&'a self, views: &'a [View<'a>]) -> Observation<'a> {
        Observation {
            views,
            proprio: &self.proprio,
            task: Default::default(),
            want_tracks: false,
        }
    }

    /// Every byte a request carries, in one buffer (what the socket and gRPC clients send):
    /// each view's image and labels, then the proprio.
    pub fn concatenated(&self) -> Vec<u8> {
        let mut bytes = Vec::new();
        for (rgb, seg) in self.rgb.iter().zip(&self.seg) {
            bytes.extend_from_slice(rgb);
            bytes.extend_from_slice(seg.as_deref().unwrap_or_default());
        }
        for p in &self.proprio {
            bytes.extend_from_slice(&p.to_le_bytes());
        }
        bytes
    }

    /// The views.
    pub fn views(&self) -> Vec<View<'_>> {
        self.rgb
            .iter()
            .zip(&self.seg)
            .zip(&self.dims)
            .enumerate()
            .map(|(i, ((rgb, seg), &(width, height)))| View {
                role: if i == 0 {
                    ViewRole::External
                } else {
                    ViewRole::Wrist
                },
                width,
                height,
                rgb,
                segmentation: seg.as_deref(),
            })
            .collect()
    }
}

/// Starts `Server<ChecksumEngine>` shaped for `payload` in a thread; with `sampling` it samples
/// 32 query points per view as the real checkpoints do (in the label maps for (a), on the grid
/// for (b), which has none). Returns its stop flag and handle.
pub fn start_checksum_server(
    name: &str,
    domain: &str,
    payload: Payload,
    (wait_mode, spin_us): (WaitMode, u64),
    sampling: bool,
) -> anyhow::Result<(
    std::sync::Arc<std::sync::atomic::AtomicBool>,
    std::thread::JoinHandle<anyhow::Result<()>>,
)> {
    let mut spec = NoopEngine::default_spec();
    spec.views = (0..payload.views().len())
        .map(|i| {
            if i == 0 {
                ViewRole::External
            } else {
                ViewRole::Wrist
            }
        })
        .collect();
    spec.proprio_dim = PROPRIO;
    let config = if payload.views().iter().all(|&(_, _, seg)| seg) {
        SamplingConfig::pull_cube_tool()
    } else {
        SamplingConfig::atm_grid()
    };
    if sampling {
        spec.points_per_view = config.points_per_view as usize;
        spec.sampling = Some(config);
    }
    let config = ServiceConfig {
        name: name.to_owned(),
        domain: Some(domain.to_owned()),
        wait_mode,
        spin_before_sleep_us: spin_us,
        ..ServiceConfig::default()
    };
    let (tx, rx) = mpsc::channel();
    let handle = std::thread::spawn(move || -> anyhow::Result<()> {
        let engine = ChecksumEngine {
            inner: NoopEngine::new(spec),
        };
        let mut server = Server::new(config, engine)?;
        let _ = tx.send(server.stop_flag());
        server.serve()?;
        Ok(())
    });
    let stop = rx.recv().context("the service thread failed to start")?;
    Ok((stop, handle))
}

/// How the bench hands its observation to the client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fill {
    /// `Client::step_into`: one copy from the bench's buffers into shared memory.
    Copy,
    /// `Client::loan_step`: each step's frame is produced in place, as a renderer writing into
    /// the loan would: every RGB byte written (no source read), the label maps copied in.
    InPlace,
    /// As `InPlace`, and the service samples the query points as the real service does (the
    /// other transports' servers do not: these rows are samtm's real path, not a comparison).
    InPlaceSampled,
}

impl Fill {
    /// All, in output order.
    pub const ALL: [Fill; 3] = [Fill::Copy, Fill::InPlace, Fill::InPlaceSampled];

    /// Transport name in the output.
    pub fn transport(self) -> &'static str {
        match self {
            Fill::Copy => "samtm-shm",
            Fill::InPlace => "samtm-shm-inplace",
            Fill::InPlaceSampled => "samtm-inplace+qp",
        }
    }
}

/// Round-trip latency of the service path with a network that only reads the payload.
pub fn latency(
    payload: Payload,
    mode: Mode,
    fill: Fill,
    spin_us: u64,
    warmup: usize,
    iterations: usize,
) -> anyhow::Result<Figures> {
    let domain = format!("bench{}", std::process::id());
    let name = format!("ipc-{}-{:?}-{:?}", payload as u8, mode, fill).to_lowercase();
    let wait_mode = if mode == Mode::Poll {
        WaitMode::Poll
    } else {
        WaitMode::Blocking
    };
    let spin_us = if mode == Mode::SpinThenSleep {
        spin_us
    } else {
        0
    };
    let sampling = fill == Fill::InPlaceSampled;
    let (stop, handle) =
        start_checksum_server(&name, &domain, payload, (wait_mode, spin_us), sampling)?;
    let result = (|| -> anyhow::Result<Vec<Duration>> {
        let mut client = Client::connect(ClientConfig {
            name: name.clone(),
            domain: Some(domain.clone()),
            wait: if mode == Mode::Poll {
                ClientWait::Poll
            } else {
                ClientWait::Blocking
            },
            notify_service: mode != Mode::Poll,
            initial_request_bytes: payload.bytes(),
            spin_before_sleep: Duration::from_micros(spin_us),
            ..ClientConfig::default()
        })?;
        client.start_episode(EpisodeOptions {
            period: Some(1),
            ..EpisodeOptions::default()
        });
        let buffers = ObsBuffers::new(payload);
        let copied_sum = checksum(&buffers.concatenated());
        let copied = checksum_f32(copied_sum);
        let views = buffers.views();
        let obs = buffers.observation(&views);
        let specs: Vec<_> = views.iter().map(|v| v.spec()).collect();
        let shape = StepShape {
            views: &specs,
            proprio_len: PROPRIO,
            task: TaskSpec::None,
            want_tracks: false,
        };
        // In place, the bench renders each step's frame into the loan: every RGB byte is the
        // step's counter (written, never read from elsewhere, as a renderer writes its
        // output), the label maps are copied from the bench's buffers (the query-point
        // sampler needs real masks), the proprio is set. So the checksum of step i is the
        // copied frame's less its RGB bytes, plus the counter once per RGB byte.
        let rgb_bytes: usize = views.iter().map(|v| v.rgb.len()).sum();
        let labels_and_proprio = views
            .iter()
            .fold(copied_sum, |sum, v| sum.wrapping_sub(checksum(v.rgb)));
        let rendered = |i: usize| {
            checksum_f32(
                labels_and_proprio.wrapping_add((i as u8 as u32).wrapping_mul(rgb_bytes as u32)),
            )
        };
        let mut out = StepResult::default();
        let mut samples = Vec::with_capacity(iterations);
        for i in 0..warmup + iterations {
            let (expected, took) = match fill {
                Fill::Copy => {
                    let t = Instant::now();
                    client.step_into(&obs, &mut out)?;
                    (copied, t.elapsed())
                }
                Fill::InPlace | Fill::InPlaceSampled => {
                    // Timed: the loan and the round trip, not the rendering (which the copy
                    // rows do not time either: their frame exists before the step).
                    let t = Instant::now();
                    let mut loan = client.loan_step(&shape)?;
                    let loaned = t.elapsed();
                    for (v, view) in views.iter().enumerate() {
                        loan.rgb_mut(v)?.fill(i as u8);
                        if let (Some(dst), Some(seg)) =
                            (loan.segmentation_mut(v)?, view.segmentation)
                        {
                            dst.copy_from_slice(seg);
                        }
                    }
                    loan.set_proprio(&buffers.proprio)?;
                    let t = Instant::now();
                    loan.send(&mut out)?;
                    (rendered(i), loaned + t.elapsed())
                }
            };
            anyhow::ensure!(
                out.chunk.first() == Some(&expected),
                "the service's checksum {:?} is not the payload's {expected}",
                out.chunk.first()
            );
            if i >= warmup {
                samples.push(took);
            }
        }
        Ok(samples)
    })();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    handle
        .join()
        .map_err(|_| anyhow::anyhow!("service thread panicked"))??;
    let mut samples = result?;
    Ok(Figures::from_samples(
        fill.transport(),
        mode.name(),
        payload.name(),
        &mut samples,
    ))
}
