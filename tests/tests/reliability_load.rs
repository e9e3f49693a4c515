//! Load (issue 6, part 3): 8 clients step at full rate (each sends its next step as soon as
//! the last one is answered) against one service process on the test checkpoint. Zero errors,
//! every client served fairly, service memory flat after the first seconds.
//!
//! `SAMTM_RELIABILITY_LOAD_S` sets the duration (default 30; the report's runs: 300, and 1800
//! for the soak). Figures go to stderr as `FIGURE load ...` lines; during long runs the
//! service's RSS is printed every minute.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

mod reliability_support;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use reliability_support::*;
use samtm_client::{EpisodeOptions, Metric};
use samtm_tests::{connect, proprio_dim, unique_domain, SyntheticEpisode};

const CLIENTS: usize = 8;

fn percentile(sorted: &[Duration], q: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn eight_clients_at_full_rate_with_zero_errors() {
    let seconds: u64 = std::env::var("SAMTM_RELIABILITY_LOAD_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let domain = unique_domain("load");
    let name = "load";
    let service = ReadyService::start(&domain, name, &[]);
    let stop = AtomicBool::new(false);
    let measuring = AtomicBool::new(false);
    let latencies: Vec<Mutex<Vec<Duration>>> =
        (0..CLIENTS).map(|_| Mutex::new(Vec::new())).collect();
    let errors = Mutex::new(Vec::<String>::new());
    let warm_in = Duration::from_secs(3);
    let (mut rss_start, mut rss_first_half, mut rss_peak, mut rss_end) = (0, 0, 0, 0);
    let mut measured = Duration::ZERO;
    let (before, after) = std::thread::scope(|scope| {
        // A failed assertion below must stop the client threads, or the scope never ends.
        let _stop_on_exit = StopOnDrop(&stop);
        for i in 0..CLIENTS {
            let (domain, stop, measuring, latencies, errors) =
                (&domain, &stop, &measuring, &latencies, &errors);
            scope.spawn(move || {
                let mut client = connect(domain, name).unwrap();
                let mut ep = SyntheticEpisode::new(300 + i as u64, proprio_dim());
                let mut out = samtm_client::StepResult::default();
                let mut episode = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    // Episodes of 200 steps, so session starts are part of the load.
                    if client.next_step().is_multiple_of(200) {
                        episode += 1;
                        client.start_episode(EpisodeOptions {
                            episode_id: episode,
                            seed: 300 + i as u64,
                            ..Default::default()
                        });
                    }
                    ep.render(client.next_step());
                    let views = ep.views();
                    match client.step_into(&ep.observation(&views, false), &mut out) {
                        Ok(()) if measuring.load(Ordering::Relaxed) => {
                            latencies[i].lock().unwrap().push(out.round_trip)
                        }
                        Ok(()) => {}
                        Err(e) => errors.lock().unwrap().push(format!("client {i}: {e}")),
                    }
                }
            });
        }
        let mut health = connect(&domain, name).unwrap();
        // Warm-in: every client served a few steps (full batches seen), and at least 3 s.
        std::thread::sleep(warm_in);
        let warm_deadline = Instant::now() + Duration::from_secs(120);
        while health.health().unwrap().get(Metric::ModelSteps) < 4 * CLIENTS as u64 {
            assert!(
                Instant::now() < warm_deadline,
                "clients not served during the warm-in"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        let before = health.health().unwrap();
        rss_start = rss_kib(service.pid());
        measuring.store(true, Ordering::Relaxed);
        let started = Instant::now();
        let end = started + Duration::from_secs(seconds);
        let mut next_print = started + Duration::from_secs(60);
        while Instant::now() < end {
            std::thread::sleep(
                Duration::from_millis(200).min(end.saturating_duration_since(Instant::now())),
            );
            let rss = rss_kib(service.pid());
            rss_peak = rss_peak.max(rss);
            if started.elapsed() < Duration::from_secs(seconds) / 2 {
                rss_first_half = rss_first_half.max(rss);
            }
            if Instant::now() >= next_print {
                next_print += Duration::from_secs(60);
                eprintln!(
                    "load t={:.0}s service RSS {rss} KiB",
                    started.elapsed().as_secs_f64()
                );
            }
        }
        measuring.store(false, Ordering::Relaxed);
        measured = started.elapsed();
        let after = health.health().unwrap();
        rss_end = rss_kib(service.pid());
        stop.store(true, Ordering::Relaxed);
        (before, after)
    });
    let per_client: Vec<usize> = latencies.iter().map(|l| l.lock().unwrap().len()).collect();
    let mut all: Vec<Duration> = latencies
        .into_iter()
        .flat_map(|l| l.into_inner().unwrap())
        .collect();
    all.sort();
    let total = all.len();
    let errors = errors.into_inner().unwrap();
    let d = |x: Duration| x.as_secs_f64() * 1e3;
    eprintln!(
        "FIGURE load: {CLIENTS} clients, {:.0} s: {total} steps, {:.1} steps/s; round trip p50 {:.2} ms, p99 {:.2} ms, \
         p99.9 {:.2} ms, max {:.2} ms; {} errors; model runs {} for {} model steps; service-side p99 {:.2} ms; \
         per client {per_client:?}; service RSS {rss_start} -> {rss_end} KiB (peak {rss_peak}, first-half peak {rss_first_half})",
        measured.as_secs_f64(),
        total as f64 / measured.as_secs_f64(),
        d(percentile(&all, 0.5)),
        d(percentile(&all, 0.99)),
        d(percentile(&all, 0.999)),
        d(*all.last().unwrap()),
        errors.len(),
        after.get(Metric::ModelRuns) - before.get(Metric::ModelRuns),
        after.get(Metric::ModelSteps) - before.get(Metric::ModelSteps),
        after.get(Metric::P99Ns) as f64 / 1e6,
    );
    assert!(
        errors.is_empty(),
        "{} errors, first: {:?}",
        errors.len(),
        errors.first()
    );
    assert_eq!(
        after.get(Metric::Errors),
        before.get(Metric::Errors),
        "the service counted errors"
    );
    let mean = total / CLIENTS;
    assert!(
        per_client.iter().all(|&n| n * 4 >= mean),
        "a client was starved: {per_client:?}"
    );
    // No sustained growth: the allocator reaches its high-water mark within the first minute
    // or two (larger batches, first episodes; RSS then moves by tens of MiB with the batch
    // sizes), so the check needs a run of 5 minutes or more: at the end the RSS may exceed the
    // first half's peak by at most 2 MiB. Shorter runs (CI) only report it.
    if seconds >= 300 {
        assert!(
            rss_end <= rss_first_half + 2048,
            "service RSS at the end {rss_end} KiB > first-half peak {rss_first_half} KiB + 2 MiB"
        );
    }
}
