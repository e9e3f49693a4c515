//! The samtm service path over iceoryx2: `Server<NoopEngine>` in a thread, the real client.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use samtm_client::{
    Client, ClientConfig, ClientWait, EpisodeOptions, Observation, StepResult, StepShape, TaskSpec,
    View,
};
use samtm_service::{NoopEngine, Server, ServiceConfig, WaitMode};
use samtm_shm_schemas::ViewRole;

use super::{Figures, Payload, PROPRIO};

/// Client and service wait mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Both spin.
    Poll,
    /// Both sleep on events.
    Blocking,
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

/// Starts `Server<NoopEngine>` shaped for `payload` in a thread; returns its stop flag and handle.
pub fn start_noop_server(
    name: &str,
    domain: &str,
    payload: Payload,
    wait_mode: WaitMode,
    spin_us: u64,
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
    let config = ServiceConfig {
        name: name.to_owned(),
        domain: Some(domain.to_owned()),
        wait_mode,
        spin_before_sleep_us: spin_us,
        ..ServiceConfig::default()
    };
    let (tx, rx) = mpsc::channel();
    let handle = std::thread::spawn(move || -> anyhow::Result<()> {
        let mut server = Server::new(config, NoopEngine::new(spec))?;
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
    /// `Client::loan_step`: the views are produced in place (as a renderer writing into the
    /// loan would); the bench writes proprio and a frame counter per view, no image copy.
    InPlace,
}

impl Fill {
    /// Both, in output order.
    pub const ALL: [Fill; 2] = [Fill::Copy, Fill::InPlace];

    /// Transport name in the output.
    pub fn transport(self) -> &'static str {
        match self {
            Fill::Copy => "samtm-shm",
            Fill::InPlace => "samtm-shm-inplace",
        }
    }
}

/// Round-trip latency of the service path with a no-op network.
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
    let (stop, handle) = start_noop_server(&name, &domain, payload, wait_mode, spin_us)?;
    let result = (|| -> anyhow::Result<Vec<Duration>> {
        let mut client = Client::connect(ClientConfig {
            name: name.clone(),
            domain: Some(domain.clone()),
            wait: if mode == Mode::Poll {
                ClientWait::Poll
            } else {
                ClientWait::Blocking
            },
            notify_service: mode == Mode::Blocking,
            initial_request_bytes: payload.bytes(),
            spin_before_sleep: Duration::from_micros(spin_us),
            ..ClientConfig::default()
        })?;
        client.start_episode(EpisodeOptions {
            period: Some(1),
            ..EpisodeOptions::default()
        });
        let buffers = ObsBuffers::new(payload);
        let views = buffers.views();
        let obs = buffers.observation(&views);
        let specs: Vec<_> = views.iter().map(|v| v.spec()).collect();
        let shape = StepShape {
            views: &specs,
            proprio_len: PROPRIO,
            task: TaskSpec::None,
            want_tracks: false,
        };
        let mut out = StepResult::default();
        let mut samples = Vec::with_capacity(iterations);
        for i in 0..warmup + iterations {
            let t = Instant::now();
            match fill {
                Fill::Copy => client.step_into(&obs, &mut out)?,
                Fill::InPlace => {
                    let mut loan = client.loan_step(&shape)?;
                    for v in 0..specs.len() {
                        loan.rgb_mut(v)?[0] = i as u8;
                    }
                    loan.set_proprio(&buffers.proprio)?;
                    loan.send(&mut out)?;
                }
            }
            if i >= warmup {
                samples.push(t.elapsed());
            }
        }
        Ok(samples)
    })();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    handle
        .join()
        .map_err(|_| anyhow::anyhow!("service thread panicked"))??;
    let mut samples = result?;
    let mode_name = if mode == Mode::Poll {
        "poll"
    } else {
        "blocking"
    };
    Ok(Figures::from_samples(
        fill.transport(),
        mode_name,
        payload.name(),
        &mut samples,
    ))
}
