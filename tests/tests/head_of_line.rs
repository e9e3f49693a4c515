//! Issue 12, item 2: a slow model step does not stall the other clients. A real
//! `samtm-service` process serves an atm-preset checkpoint (hundreds of milliseconds per step
//! on these CPUs) to client A, which queries the model at every step; client B's health
//! requests and its steps between queries must not wait for A's batches. Measured against the
//! same service with the model inline (`--inline-model`, the loop waits for every batch) and
//! against B alone. Prints `FIGURE hol` lines (`cargo test --release -p samtm-tests --test
//! head_of_line -- --nocapture`); the assertion is a ratio, not a wall-clock target.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use samtm_client::EpisodeOptions;
use samtm_models::{Checkpoint, Preset, Variant};
use samtm_tests::{connect, unique_domain, ServiceProcess, SyntheticEpisode};

const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");
/// B's query period and chunk: 7 of every 8 steps are answered from the chunks.
const B_PERIOD: u32 = 8;
const B_PERIODS: usize = 3;
const HEALTH_REQUESTS: usize = 100;

/// The atm preset (ATM variant: grid points) with an 8-action chunk and a one-step window,
/// so B's steps between queries have no frame to observe and are pure chunk replies.
fn write_checkpoint(dir: &Path) -> usize {
    let mut config = Checkpoint::init_random(Preset::Atm, Variant::Atm, 4)
        .unwrap()
        .config;
    config.policy.window = 1;
    // ATM acts one step at a time; B needs a chunk to be answered from between queries.
    config.policy.chunk = B_PERIOD as usize;
    config.chunk = B_PERIOD as usize;
    let ck = Checkpoint::init_with_config(config, 4, &candle_core::Device::Cpu).unwrap();
    ck.save(dir).unwrap();
    ck.config.policy.proprio_dims.iter().sum()
}

#[derive(Debug)]
struct Figures {
    between_queries: Vec<Duration>,
    health: Vec<Duration>,
    a_steps: u64,
    a_step_mean: Duration,
}

fn quantile(v: &mut [Duration], q: f64) -> Duration {
    v.sort();
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// B's round trips while A (if `with_a`) steps as fast as the model lets it.
fn measure(dir: &Path, proprio: usize, extra: &[&str], with_a: bool) -> Figures {
    let domain = unique_domain("hol");
    let _service = ServiceProcess::spawn_with(SERVICE, dir, &domain, "hol", extra);
    let stop = AtomicBool::new(false);
    let a_steps = AtomicU64::new(0);
    let a_busy_us = AtomicU64::new(0);
    std::thread::scope(|scope| {
        if with_a {
            let (domain, stop, a_steps, a_busy_us) = (&domain, &stop, &a_steps, &a_busy_us);
            scope.spawn(move || {
                let mut a = connect(domain, "hol").unwrap();
                a.start_episode(EpisodeOptions {
                    period: Some(1),
                    ..Default::default()
                });
                let mut ep = SyntheticEpisode::new(1, proprio);
                while !stop.load(Ordering::Relaxed) {
                    ep.render(a.next_step());
                    let views = ep.views();
                    let started = Instant::now();
                    a.step(&ep.observation(&views, false)).unwrap();
                    a_busy_us.fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
                    a_steps.fetch_add(1, Ordering::Relaxed);
                }
            });
            // B starts once A's model steps are under way.
            while a_steps.load(Ordering::Relaxed) < 2 {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let mut b = connect(&domain, "hol").unwrap();
        b.start_episode(EpisodeOptions {
            period: Some(B_PERIOD),
            chunk: Some(B_PERIOD),
            ..Default::default()
        });
        let mut ep = SyntheticEpisode::new(2, proprio);
        let (mut between_queries, mut health) = (Vec::new(), Vec::new());
        for _ in 0..B_PERIODS * B_PERIOD as usize {
            ep.render(b.next_step());
            let views = ep.views();
            let started = Instant::now();
            let r = b.step(&ep.observation(&views, false)).unwrap();
            if !r.model_ran {
                between_queries.push(started.elapsed());
            }
            let started = Instant::now();
            b.health().unwrap();
            health.push(started.elapsed());
        }
        while health.len() < HEALTH_REQUESTS {
            let started = Instant::now();
            b.health().unwrap();
            health.push(started.elapsed());
            std::thread::sleep(Duration::from_millis(7));
        }
        stop.store(true, Ordering::Relaxed);
        let n = a_steps.load(Ordering::Relaxed);
        Figures {
            between_queries,
            health,
            a_steps: n,
            a_step_mean: Duration::from_micros(a_busy_us.load(Ordering::Relaxed) / n.max(1)),
        }
    })
}

/// Prints the figures; returns the worst p99 of B's two kinds of request.
fn report(label: &str, f: &mut Figures) -> Duration {
    let (bq50, bq99) = (
        quantile(&mut f.between_queries, 0.5),
        quantile(&mut f.between_queries, 0.99),
    );
    let (h50, h99) = (quantile(&mut f.health, 0.5), quantile(&mut f.health, 0.99));
    eprintln!(
        "FIGURE hol {label}: B between queries p50 {:.3} ms p99 {:.3} ms ({} steps); B health p50 {:.3} ms p99 {:.3} ms ({}); A {} steps, mean {:.1} ms",
        bq50.as_secs_f64() * 1e3,
        bq99.as_secs_f64() * 1e3,
        f.between_queries.len(),
        h50.as_secs_f64() * 1e3,
        h99.as_secs_f64() * 1e3,
        f.health.len(),
        f.a_steps,
        f.a_step_mean.as_secs_f64() * 1e3,
    );
    bq99.max(h99)
}

#[test]
fn a_slow_model_step_does_not_stall_other_clients() {
    let dir = tempfile::tempdir().unwrap();
    let proprio = write_checkpoint(dir.path());
    // One compute thread: the other core stays free for the serving loop, as the README
    // advises beside a simulator.
    let threads = ["--threads", "1"];
    report(
        "B alone",
        &mut measure(dir.path(), proprio, &threads, false),
    );
    let mut threaded = measure(dir.path(), proprio, &threads, true);
    let threaded_worst = report("A + B, model thread", &mut threaded);
    // The model's threads in the idle scheduling class: B's requests wake the loop and take
    // the core from the model at once instead of after its time slice.
    let idle_args = ["--threads", "1", "--compute-priority", "idle"];
    let mut idle = measure(dir.path(), proprio, &idle_args, true);
    let idle_worst = report("A + B, model thread, idle class", &mut idle);
    assert!(
        idle_worst < idle.a_step_mean / 10,
        "B's p99 {idle_worst:?} with an idle-class model thread against A's mean step {:?}",
        idle.a_step_mean
    );
    let inline_args = ["--threads", "1", "--inline-model"];
    let mut inline = measure(dir.path(), proprio, &inline_args, true);
    let inline_worst = report("A + B, model inline", &mut inline);
    // With the model thread B's p99 stays far below one of A's steps ...
    let a_step = threaded.a_step_mean;
    assert!(
        threaded_worst < a_step / 10,
        "B's p99 {threaded_worst:?} with the model thread against A's mean step {a_step:?}"
    );
    // ... and with the model inline B's requests wait for A's batches (so the check above
    // sees the property it is named after).
    assert!(
        inline_worst > inline.a_step_mean / 10,
        "with the model inline B's p99 {inline_worst:?} does not wait for A's steps ({:?})",
        inline.a_step_mean
    );
}
