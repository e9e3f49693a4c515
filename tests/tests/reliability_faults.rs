//! Faults (issue 6, part 2), over real processes and real shared memory:
//! - clients killed with SIGKILL mid-request while 4 other clients run;
//! - the service killed with SIGKILL and restarted while clients run;
//! - SIGTERM and SIGINT: clean exit, no stale files;
//! - truncated or corrupted checkpoints: a clear error at start-up.
//!
//! Counts: `SAMTM_RELIABILITY_KILLS` (default 100), `SAMTM_RELIABILITY_RESTARTS` (default 20).
//! Each test prints its figures on stderr (`cargo test ... -- --nocapture`).

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

mod reliability_support;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use reliability_support::*;
use samtm_client::{Client, ClientConfig, ConnectError, EpisodeOptions, Metric, StepError};
use samtm_tests::{connect, proprio_dim, unique_domain, ClientProcess, SyntheticEpisode};

/// The two tests that kill processes by the hundred and the one that times a rejoin take turns:
/// on a 2-core machine the kill test's process churn stalled the restart test's clients past
/// its 1 s bound (CI, session 33: 1.34 s, all four clients slow in the same restarts), which is
/// the machine's load, not the rejoin the test is named after.
static CHURN: Mutex<()> = Mutex::new(());

fn churn_turn() -> std::sync::MutexGuard<'static, ()> {
    // A test that failed while holding it must not fail the others.
    CHURN.lock().unwrap_or_else(|e| e.into_inner())
}

fn count(var: &str, default: usize) -> usize {
    std::env::var(var)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

#[test]
fn killed_clients_disturb_no_other_and_leak_nothing() {
    let _turn = churn_turn();
    let kills = count("SAMTM_RELIABILITY_KILLS", 100);
    let domain = unique_domain("kill9");
    let name = "kill9";
    let service = ReadyService::start(&domain, name, &[]);
    let stop = AtomicBool::new(false);
    let errors = Mutex::new(Vec::<String>::new());
    let steps: Vec<AtomicU64> = (0..4).map(|_| AtomicU64::new(0)).collect();
    std::thread::scope(|scope| {
        // A failed assertion below must stop the client threads, or the scope never ends.
        let _stop_on_exit = StopOnDrop(&stop);
        for (i, counter) in steps.iter().enumerate() {
            let (domain, stop, errors) = (&domain, &stop, &errors);
            scope.spawn(move || {
                let mut client = connect(domain, name).unwrap();
                client.start_episode(EpisodeOptions {
                    seed: 100 + i as u64,
                    period: Some(1),
                    ..Default::default()
                });
                let mut ep = SyntheticEpisode::new(100 + i as u64, proprio_dim());
                while !stop.load(Ordering::Relaxed) {
                    ep.render(client.next_step());
                    let views = ep.views();
                    match client.step(&ep.observation(&views, false)) {
                        Ok(_) => {
                            counter.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => errors.lock().unwrap().push(format!("client {i}: {e}")),
                    }
                }
            });
        }
        let mut health = connect(&domain, name).unwrap();
        let wait_open = |health: &mut samtm_client::Client, n: u64| {
            let deadline = Instant::now() + Duration::from_secs(20);
            loop {
                let h = health.health().unwrap();
                if h.get(Metric::OpenSessions) == n {
                    return h;
                }
                assert!(
                    Instant::now() < deadline,
                    "open sessions stay at {}, expected {n}",
                    h.get(Metric::OpenSessions)
                );
                std::thread::sleep(Duration::from_millis(20));
            }
        };
        // Victims run 4 at a time; each serves 1 or 2 steps and is inside its next request
        // when the signal lands.
        let kill_batch = |seeds: std::ops::Range<u64>| {
            let mut victims: Vec<ClientProcess> = seeds
                .clone()
                .map(|s| ClientProcess::spawn(CLIENT, &domain, name, s, 0))
                .collect();
            for (victim, seed) in victims.iter_mut().zip(seeds) {
                for _ in 0..1 + seed % 2 {
                    let line = victim.next_line().expect("victim output");
                    assert!(line.starts_with("step "), "{line}");
                }
                victim.kill();
            }
        };
        wait_open(&mut health, 4);
        // Warm-up kills, so the figures below compare steady states.
        kill_batch(1000..1004);
        let base = wait_open(&mut health, 4);
        let files_before = settle_domain_files(&domain, None);
        let rss_before = rss_kib(service.pid());
        let steps_before: u64 = steps.iter().map(|s| s.load(Ordering::Relaxed)).sum();
        let started = Instant::now();
        for k in (0..kills as u64).step_by(4) {
            kill_batch(2000 + k..2000 + (k + 4).min(kills as u64));
        }
        let kill_time = started.elapsed();
        let after = wait_open(&mut health, 4);
        let files_after = settle_domain_files(&domain, Some(files_before.len()));
        let rss_after = rss_kib(service.pid());
        let (mapped, mapped_kib) = deleted_shm_mappings(service.pid());
        let served = steps.iter().map(|s| s.load(Ordering::Relaxed)).sum::<u64>() - steps_before;
        stop.store(true, Ordering::Relaxed);
        let released =
            after.get(Metric::SessionsReleasedDead) - base.get(Metric::SessionsReleasedDead);
        eprintln!(
            "FIGURE kill9: {kills} clients killed in {:.1} s; others served {served} steps, {} errors; \
             sessions released {released}; shm+meta files {} -> {}; service RSS {rss_before} -> {rss_after} KiB; \
             service still maps {mapped} removed segments ({mapped_kib} KiB resident); leaked files {:?}",
            kill_time.as_secs_f64(),
            errors.lock().unwrap().len(),
            files_before.len(),
            files_after.len(),
            files_after.iter().filter(|f| !files_before.contains(f)).map(|f| f.extension().map(|e| e.to_string_lossy().into_owned())).collect::<Vec<_>>()
        );
        assert_eq!(
            released, kills as u64,
            "every killed client's session is released"
        );
        assert_eq!(
            files_after, files_before,
            "shared-memory or metadata files leaked"
        );
        // Service memory: RSS is reported, not asserted: it moves by tens of MiB with the batch
        // sizes (allocator high-water mark, see docs/reliability.md). What a killed client
        // could leak in the service is its data segment, still mapped after its removal:
        // that is measured directly.
        assert_eq!(
            mapped, 0,
            "the service still maps {mapped} removed segments ({mapped_kib} KiB resident)"
        );
        assert!(steps.iter().all(|s| s.load(Ordering::Relaxed) > 0));
        assert!(
            served > kills as u64,
            "the other clients were starved: {served} steps"
        );
    });
    let errors = errors.into_inner().unwrap();
    assert!(errors.is_empty(), "other clients saw errors: {errors:?}");
}

#[test]
fn a_killed_and_restarted_service_is_rejoined_within_a_second() {
    let _turn = churn_turn();
    let restarts = count("SAMTM_RELIABILITY_RESTARTS", 20);
    let domain = unique_domain("restart9");
    let name = "restart9";
    let mut service = ReadyService::start(&domain, name, &[]);
    let stop = AtomicBool::new(false);
    // Per client: instants of served steps after each failure (first success after an error).
    let recoveries: Vec<Mutex<Vec<Instant>>> = (0..4).map(|_| Mutex::new(Vec::new())).collect();
    let unexpected = Mutex::new(Vec::<String>::new());
    let served: Vec<AtomicU64> = (0..4).map(|_| AtomicU64::new(0)).collect();
    let reconnected: Vec<Mutex<Vec<Instant>>> = (0..4).map(|_| Mutex::new(Vec::new())).collect();
    let kinds: Vec<Mutex<Vec<&'static str>>> = (0..4).map(|_| Mutex::new(Vec::new())).collect();
    let ready_times = Arc::new(Mutex::new(Vec::<Instant>::new()));
    std::thread::scope(|scope| {
        // A failed assertion below must stop the client threads, or the scope never ends.
        let _stop_on_exit = StopOnDrop(&stop);
        for i in 0..4usize {
            let (domain, stop, recoveries, unexpected, served, kinds) =
                (&domain, &stop, &recoveries, &unexpected, &served, &kinds);
            let reconnected = &reconnected;
            scope.spawn(move || {
                let mut client = connect(domain, name).unwrap();
                let mut ep = SyntheticEpisode::new(200 + i as u64, proprio_dim());
                let mut failed = false;
                while !stop.load(Ordering::Relaxed) {
                    ep.render(client.next_step());
                    let views = ep.views();
                    match client.step(&ep.observation(&views, false)) {
                        Ok(_) => {
                            if failed {
                                recoveries[i].lock().unwrap().push(Instant::now());
                                failed = false;
                            }
                            served[i].fetch_add(1, Ordering::Relaxed);
                        }
                        // What a client sees when the service dies: gone, or (a request lost
                        // with the process) a timeout. Either way it reconnects by itself.
                        Err(
                            e @ (StepError::ServiceGone
                            | StepError::Timeout(_)
                            | StepError::UnknownSession(_)),
                        ) => {
                            failed = true;
                            kinds[i].lock().unwrap().push(match e {
                                StepError::ServiceGone => "gone",
                                StepError::Timeout(_) => "timeout",
                                _ => "unknown session",
                            });
                            while !stop.load(Ordering::Relaxed)
                                && client.reconnect(Duration::from_millis(200)).is_err()
                            {
                            }
                            reconnected[i].lock().unwrap().push(Instant::now());
                        }
                        Err(e) => unexpected.lock().unwrap().push(format!("client {i}: {e}")),
                    }
                }
            });
        }
        let all_served_since = |marks: &[u64]| {
            served
                .iter()
                .zip(marks)
                .all(|(s, m)| s.load(Ordering::Relaxed) > *m + 2)
        };
        for _ in 0..restarts {
            let marks: Vec<u64> = served.iter().map(|s| s.load(Ordering::Relaxed)).collect();
            let deadline = Instant::now() + Duration::from_secs(30);
            while !all_served_since(&marks) {
                assert!(
                    Instant::now() < deadline,
                    "clients were not served after a restart"
                );
                std::thread::sleep(Duration::from_millis(5));
            }
            service.kill9();
            service = ReadyService::start(&domain, name, &[]);
            ready_times.lock().unwrap().push(service.ready_at());
        }
        let marks: Vec<u64> = served.iter().map(|s| s.load(Ordering::Relaxed)).collect();
        let deadline = Instant::now() + Duration::from_secs(30);
        while !all_served_since(&marks) {
            assert!(
                Instant::now() < deadline,
                "clients were not served after the last restart"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        stop.store(true, Ordering::Relaxed);
    });
    let ready = ready_times.lock().unwrap().clone();
    let mut worst = Duration::ZERO;
    let mut all = Vec::new();
    let mut slow = Vec::new();
    for (i, r) in recoveries.iter().enumerate() {
        let r = r.lock().unwrap();
        let k = kinds[i].lock().unwrap();
        assert_eq!(
            r.len(),
            restarts,
            "client {i} recovered {} times for {restarts} restarts",
            r.len()
        );
        for (n, (ready_at, back)) in ready.iter().zip(r.iter()).enumerate() {
            let took = back.saturating_duration_since(*ready_at);
            worst = worst.max(took);
            all.push(took);
            if took >= Duration::from_secs(1) {
                slow.push(format!(
                    "restart {n} client {i}: {:.2} s after {:?}",
                    took.as_secs_f64(),
                    k.get(n)
                ));
            }
        }
    }
    all.sort();
    // Reconnected: the client found the new service and its health query was answered.
    let mut rejoin: Vec<Duration> = Vec::new();
    for r in &reconnected {
        for (ready_at, at) in ready.iter().zip(r.lock().unwrap().iter()) {
            rejoin.push(at.saturating_duration_since(*ready_at));
        }
    }
    rejoin.sort();
    let worst_rejoin = rejoin.last().copied().unwrap_or_default();
    eprintln!(
        "FIGURE restart9 reconnect: median {:.0} ms, worst {:.0} ms after the new service logged \"serving\" ({} reconnects)",
        rejoin.get(rejoin.len() / 2).map_or(0.0, |d| d.as_secs_f64() * 1e3),
        worst_rejoin.as_secs_f64() * 1e3,
        rejoin.len()
    );
    let counts = |what: &str| {
        kinds
            .iter()
            .map(|k| k.lock().unwrap().iter().filter(|x| **x == what).count())
            .sum::<usize>()
    };
    eprintln!(
        "FIGURE restart9 recoveries: median {:.0} ms, {} of {} under 1 s; errors seen: {} gone, {} timeout, {} unknown session; slow: {slow:?}",
        all[all.len() / 2].as_secs_f64() * 1e3,
        all.iter().filter(|d| **d < Duration::from_secs(1)).count(),
        all.len(),
        counts("gone"),
        counts("timeout"),
        counts("unknown session")
    );
    let unexpected = unexpected.into_inner().unwrap();
    eprintln!(
        "FIGURE restart9: {restarts} SIGKILL restarts, 4 clients; worst time from the new service serving \
         to a client served again: {:.0} ms; start-up of the last instance (spawn to serving) {:.0} ms",
        worst.as_secs_f64() * 1e3,
        service.startup().as_secs_f64() * 1e3
    );
    assert!(unexpected.is_empty(), "{unexpected:?}");
    assert_eq!(rejoin.len(), 4 * restarts);
    assert!(
        worst_rejoin < Duration::from_secs(1),
        "a client needed {worst_rejoin:?} to reconnect"
    );
    // Served again: reconnect plus one model step (an episode start), seconds on a loaded box.
    assert!(
        worst < Duration::from_secs(10),
        "a client needed {worst:?} to be served again"
    );
    drop(service);
    // Every file of the killed instances was cleaned up by the restarted ones.
    let left = settle_domain_files(&domain, Some(0));
    assert!(
        left.is_empty(),
        "stale files after the last instance stopped: {left:?}"
    );
}

#[test]
fn sigterm_and_sigint_exit_cleanly_without_stale_files() {
    for (sig, tag) in [(libc::SIGTERM, "term"), (libc::SIGINT, "int")] {
        let domain = unique_domain(tag);
        let mut service = ReadyService::start(&domain, tag, &[]);
        let mut client = connect(&domain, tag).unwrap();
        let mut ep = SyntheticEpisode::new(7, proprio_dim());
        ep.render(0);
        let views = ep.views();
        client.step(&ep.observation(&views, false)).unwrap();
        let sent = Instant::now();
        service.signal(sig);
        let status = service
            .wait_exit(Duration::from_secs(10))
            .expect("no exit within 10 s");
        let took = sent.elapsed();
        assert!(status.success(), "{tag}: {status:?}");
        assert!(matches!(client.health(), Err(StepError::ServiceGone)));
        drop(client);
        let left = settle_domain_files(&domain, Some(0));
        eprintln!(
            "FIGURE {tag}: exit {status:?} after {:.0} ms, {} files left",
            took.as_secs_f64() * 1e3,
            left.len()
        );
        assert!(left.is_empty(), "{tag}: stale files {left:?}");
    }
}

#[test]
fn a_full_service_gives_a_typed_error_and_admits_a_client_once_a_slot_frees() {
    let domain = unique_domain("crowded");
    let name = "crowded";
    let _service = ReadyService::start(&domain, name, &[]);
    let mut clients: Vec<Client> = (0..samtm_shm_schemas::ports::MAX_CLIENTS)
        .map(|_| connect(&domain, name).unwrap())
        .collect();
    let config = |timeout| ClientConfig {
        name: name.to_owned(),
        domain: Some(domain.clone()),
        connect_timeout: timeout,
        ..ClientConfig::default()
    };
    let started = Instant::now();
    let refused = Client::connect(config(Duration::from_millis(300)));
    let waited = started.elapsed();
    let message = match refused {
        Err(e @ ConnectError::Full { .. }) => e.to_string(),
        other => panic!("expected ConnectError::Full, got {other:?}"),
    };
    assert!(message.contains("is full"), "{message}");
    assert!(
        waited >= Duration::from_millis(300),
        "gave up after {waited:?}"
    );
    // A slot freed while the next client waits: it gets in and is served. (A client is not
    // Send: the waiting one lives and dies on its own thread.)
    let (admitted_at, freed_at) = std::thread::scope(|scope| {
        let waiter = scope.spawn(|| {
            let mut client = Client::connect(config(Duration::from_secs(20)))?;
            let admitted_at = Instant::now();
            let mut ep = SyntheticEpisode::new(5, proprio_dim());
            ep.render(0);
            let views = ep.views();
            client
                .step(&ep.observation(&views, false))
                .map_err(|e| anyhow::anyhow!("step after admission: {e}"))?;
            anyhow::Ok(admitted_at)
        });
        std::thread::sleep(Duration::from_millis(200));
        let freed_at = Instant::now();
        drop(clients.pop());
        (waiter.join().unwrap().unwrap(), freed_at)
    });
    eprintln!(
        "FIGURE full: {} clients; the next one refused with \"{message}\" after {:.0} ms; \
         admitted {:.0} ms after a slot freed",
        clients.len() + 1,
        waited.as_secs_f64() * 1e3,
        admitted_at.duration_since(freed_at).as_secs_f64() * 1e3
    );
}

/// What is corrupted, the file the error must name, how.
type Corruption = (&'static str, &'static str, fn(&std::path::Path));

#[test]
fn corrupted_checkpoints_are_refused_at_start_up_with_a_clear_error() {
    let cases: [Corruption; 6] = [
        ("truncated policy weights", "policy.safetensors", |d| {
            truncate(&d.join("policy.safetensors"), 0.5)
        }),
        ("truncated planner weights", "planner.safetensors", |d| {
            truncate(&d.join("planner.safetensors"), 0.9)
        }),
        ("corrupted weights header", "policy.safetensors", |d| {
            overwrite(&d.join("policy.safetensors"), 8, b"{\"garbage\":")
        }),
        ("truncated config", "config.json", |d| {
            truncate(&d.join("config.json"), 0.5)
        }),
        ("missing planner", "planner.safetensors", |d| {
            std::fs::remove_file(d.join("planner.safetensors")).unwrap()
        }),
        ("empty weights", "policy.safetensors", |d| {
            truncate(&d.join("policy.safetensors"), 0.0)
        }),
    ];
    for (what, file, corrupt) in cases {
        let dir = tempfile::tempdir().unwrap();
        copy_dir(samtm_tests::checkpoint(), dir.path());
        corrupt(dir.path());
        let domain = unique_domain("ckpt");
        let started = Instant::now();
        let out = run_service_to_exit(dir.path(), &domain, "ckpt", Duration::from_secs(60));
        let took = started.elapsed();
        let stderr = String::from_utf8_lossy(&out.stderr);
        eprintln!(
            "FIGURE ckpt {what}: exit {:?} after {:.0} ms: {}",
            out.status.code(),
            took.as_secs_f64() * 1e3,
            stderr
                .lines()
                .rev()
                .find(|l| l.contains("Error"))
                .unwrap_or("")
        );
        assert!(!out.status.success(), "{what}: the service started");
        assert!(
            !stderr.contains("panicked"),
            "{what}: panic instead of an error: {stderr}"
        );
        assert!(
            stderr.contains("checkpoint") && stderr.contains(file),
            "{what}: the error names neither the checkpoint nor {file}: {stderr}"
        );
        assert!(
            domain_files(&domain).is_empty(),
            "{what}: files left behind"
        );
    }
}
