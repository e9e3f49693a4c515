//! Throughput of the real (small) model through the service: 1, 4 and 8 clients in threads,
//! each stepping as fast as it is served, with dynamic batching on and off (blocking mode,
//! query period 1 so every step runs the networks).

use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::{mpsc, Arc, Barrier};
use std::time::{Duration, Instant};

use anyhow::Context;
use samtm_client::{Client, ClientConfig, EpisodeOptions, Metric, StepResult};
use samtm_service::candle_engine::CandleEngine;
use samtm_service::{Server, ServiceConfig, WaitMode};

use super::samtm::ObsBuffers;
use super::{Figures, Payload, Throughput};

fn one(checkpoint: &Path, clients: usize, batching: bool, secs: f64) -> anyhow::Result<Run> {
    let domain = format!("bench{}", std::process::id());
    let name = format!("tp-{clients}-{batching}");
    let mut config = ServiceConfig {
        name: name.clone(),
        domain: Some(domain.clone()),
        wait_mode: WaitMode::Blocking,
        ..ServiceConfig::default()
    };
    config.batching.enabled = batching;
    config.batching.max_wait_us = 2_000;
    let dir = checkpoint.to_path_buf();
    let (tx, rx) = mpsc::channel();
    let server = std::thread::spawn(move || -> anyhow::Result<()> {
        let mut engine = CandleEngine::load(&dir, candle_core::Device::Cpu)?;
        samtm_service::warmup::warm_up(&mut engine, 2)?;
        let mut server = Server::new(config, engine)?;
        let _ = tx.send(server.stop_flag());
        server.serve()?;
        Ok(())
    });
    let stop = rx.recv().context("the service thread failed to start")?;
    let proprio_dim: usize = samtm_models::CheckpointConfig::read(checkpoint)?
        .policy
        .proprio_dims
        .iter()
        .sum();
    let barrier = Arc::new(Barrier::new(clients));
    let workers: Vec<_> = (0..clients)
        .map(|c| {
            let (name, domain, barrier) = (name.clone(), domain.clone(), barrier.clone());
            std::thread::spawn(move || -> anyhow::Result<Vec<Duration>> {
                let mut client = Client::connect(ClientConfig {
                    name,
                    domain: Some(domain),
                    connect_timeout: Duration::from_secs(60),
                    ..ClientConfig::default()
                })?;
                client.start_episode(EpisodeOptions {
                    period: Some(1),
                    seed: c as u64,
                    ..EpisodeOptions::default()
                });
                let mut buffers = ObsBuffers::new(Payload::TwoSmallViews);
                buffers.proprio = vec![0.1 * c as f32; proprio_dim];
                let views = buffers.views();
                let obs = buffers.observation(&views);
                let mut out = StepResult::default();
                client.step_into(&obs, &mut out)?; // first step outside the timing
                barrier.wait();
                let end = Instant::now() + Duration::from_secs_f64(secs);
                let mut rtts = Vec::new();
                while Instant::now() < end {
                    client.step_into(&obs, &mut out)?;
                    rtts.push(out.round_trip);
                }
                Ok(rtts)
            })
        })
        .collect();
    let mut all = Vec::new();
    let mut err = None;
    let mut health = None;
    for w in workers {
        match w.join() {
            Ok(Ok(r)) => all.extend(r),
            Ok(Err(e)) => err = Some(e),
            Err(_) => err = Some(anyhow::anyhow!("client thread panicked")),
        }
    }
    if err.is_none() {
        let probe = Client::connect(ClientConfig {
            name: name.clone(),
            domain: Some(domain.clone()),
            ..ClientConfig::default()
        });
        match probe
            .map_err(anyhow::Error::from)
            .and_then(|mut c| Ok(c.health()?))
        {
            Ok(h) => health = Some(h),
            Err(e) => err = Some(e),
        }
    }
    stop.store(true, Ordering::Relaxed);
    server
        .join()
        .map_err(|_| anyhow::anyhow!("service thread panicked"))??;
    if let Some(e) = err {
        return Err(e);
    }
    let (model_steps, model_runs) = health.map_or((0, 0), |h| {
        (h.get(Metric::ModelSteps), h.get(Metric::ModelRuns))
    });
    Ok(Run {
        rtts: all,
        secs,
        model_steps,
        model_runs,
    })
}

/// One timed run of a configuration.
struct Run {
    rtts: Vec<Duration>,
    secs: f64,
    model_steps: u64,
    model_runs: u64,
}

impl Run {
    fn merge(&mut self, other: Run) {
        self.rtts.extend(other.rtts);
        self.secs += other.secs;
        self.model_steps += other.model_steps;
        self.model_runs += other.model_runs;
    }

    fn figures(mut self, clients: usize, batching: bool) -> Figures {
        let steps = self.rtts.len();
        let mut f = Figures::from_samples(
            "samtm-shm",
            "blocking",
            "a+model:throughput",
            &mut self.rtts,
        );
        f.throughput = Some(Throughput {
            clients,
            batching,
            steps_per_s: steps as f64 / self.secs,
            mean_batch: self.model_steps as f64 / self.model_runs.max(1) as f64,
        });
        f
    }
}

/// All throughput configurations.
pub fn run(checkpoint: Option<&Path>, secs: f64) -> anyhow::Result<Vec<Figures>> {
    let tmp = tempfile::tempdir()?;
    let dir = match checkpoint {
        Some(d) => d.to_path_buf(),
        None => {
            let dir = tmp.path().join("samtm-small");
            samtm_models::Checkpoint::init_random(
                samtm_models::Preset::SamtmSmall,
                samtm_models::Variant::Samtm,
                0,
            )?
            .save(&dir)?;
            dir
        }
    };
    // Each configuration runs twice, in the order on, off, off, on: this machine's speed
    // drifts, and a single run per configuration mostly measured which one went first.
    let mut out = Vec::new();
    for clients in [1, 4, 8] {
        let (mut on, mut off): (Option<Run>, Option<Run>) = (None, None);
        for batching in [true, false, false, true] {
            let run = one(&dir, clients, batching, secs / 2.0)?;
            let slot = if batching { &mut on } else { &mut off };
            match slot {
                Some(first) => first.merge(run),
                None => *slot = Some(run),
            }
        }
        out.extend(on.map(|r| r.figures(clients, true)));
        out.extend(off.map(|r| r.figures(clients, false)));
    }
    Ok(out)
}
