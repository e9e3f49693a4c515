//! End-to-end tests: a real `samtm-service serve` process with a real (freshly initialised)
//! checkpoint, real clients, real shared memory. Each test uses its own iceoryx2 domain.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::time::{Duration, Instant};

use samtm_client::{EpisodeOptions, Metric, StepError, StepResult};
use samtm_tests::{
    checkpoint, connect, proprio_dim, unique_domain, ClientProcess, ServiceProcess,
    SyntheticEpisode,
};

const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");
const CLIENT: &str = env!("CARGO_BIN_EXE_samtm-test-client");

fn config() -> samtm_models::CheckpointConfig {
    samtm_models::CheckpointConfig::read(checkpoint()).unwrap()
}

fn run_steps(
    client: &mut samtm_client::Client,
    ep: &mut SyntheticEpisode,
    n: u64,
    tracks: bool,
) -> Vec<StepResult> {
    (0..n)
        .map(|_| {
            let t = client.next_step();
            ep.render(t);
            let views = ep.views();
            client.step(&ep.observation(&views, tracks)).unwrap()
        })
        .collect()
}

#[test]
fn end_to_end_step_with_a_real_checkpoint() {
    let domain = unique_domain("e2e");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "e2e", &[]);
    let mut client = connect(&domain, "e2e").unwrap();
    let cfg = config();
    let (k, a) = (cfg.chunk, cfg.policy.action_dim);
    let mut ep = SyntheticEpisode::new(1, proprio_dim());
    let served = run_steps(&mut client, &mut ep, 3, true);
    let first = &served[0];
    assert!(first.model_ran);
    assert_eq!(first.action.len(), a);
    assert_eq!(first.chunk.len(), k * a);
    assert!(first.chunk.iter().all(|v| v.is_finite()));
    // Ensembling of a single chunk returns its first row.
    assert_eq!(&first.action[..], &first.chunk[..a]);
    let tracks = first.tracks.as_ref().expect("tracks asked for");
    assert_eq!(
        (tracks.views, tracks.points, tracks.len),
        (
            2,
            cfg.sampling.points_per_view as usize,
            cfg.planner.horizon
        )
    );
    assert_eq!(tracks.tracks.len(), 2 * tracks.points * tracks.len * 2);
    assert!(tracks.query_points.iter().all(|p| (0.0..=1.0).contains(p)));
    assert!(first.timings_us[samtm_client::Stage::Policy as usize] > 0);
    let health = client.health().unwrap();
    assert!(health.get(Metric::Requests) >= 4);
    assert_eq!(health.get(Metric::OpenSessions), 1);
    assert_eq!(health.get(Metric::Errors), 0);
}

#[test]
fn ensembling_matches_a_plain_reference() {
    let domain = unique_domain("ens");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "ens", &[]);
    let mut client = connect(&domain, "ens").unwrap();
    let (k, a) = (config().chunk, config().policy.action_dim);
    let (s, m) = (2usize, 0.3f32);
    client.start_episode(EpisodeOptions {
        period: Some(s as u32),
        decay: Some(m),
        seed: 5,
        ..Default::default()
    });
    let mut ep = SyntheticEpisode::new(2, proprio_dim());
    let served = run_steps(&mut client, &mut ep, 3 * k as u64, false);
    // Reference: every chunk predicted at step t0 (model ran) covers t0..t0+k.
    let mut chunks: Vec<(usize, Vec<f32>)> = Vec::new();
    for (t, r) in served.iter().enumerate() {
        if r.model_ran {
            chunks.push((t, r.chunk.clone()));
        }
        let covering: Vec<&(usize, Vec<f32>)> = chunks
            .iter()
            .filter(|(t0, _)| *t0 <= t && t < t0 + k)
            .collect();
        let mut num = vec![0.0f64; a];
        let mut den = 0.0f64;
        for (i, (t0, chunk)) in covering.iter().enumerate() {
            let w = (-(m as f64) * i as f64).exp();
            for (n, &c) in num.iter_mut().zip(&chunk[(t - t0) * a..(t - t0 + 1) * a]) {
                *n += w * c as f64;
            }
            den += w;
        }
        for (j, (&got, n)) in r.action.iter().zip(&num).enumerate() {
            let want = n / den;
            assert!(
                (got as f64 - want).abs() < 1e-5,
                "step {t} dim {j}: {got} vs {want}"
            );
        }
        assert!(
            covering.len() == (t / s + 1).min(k.div_ceil(s)),
            "step {t}: {} chunks",
            covering.len()
        );
    }
}

#[test]
fn chunk_and_period_semantics() {
    let domain = unique_domain("chunk");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "chunk", &[]);
    let mut client = connect(&domain, "chunk").unwrap();
    let a = config().policy.action_dim;
    let (k, s) = (4usize, 3usize);
    client.start_episode(EpisodeOptions {
        chunk: Some(k as u32),
        period: Some(s as u32),
        decay: Some(0.0),
        ..Default::default()
    });
    let mut ep = SyntheticEpisode::new(3, proprio_dim());
    let served = run_steps(&mut client, &mut ep, 9, false);
    for (t, r) in served.iter().enumerate() {
        assert_eq!(r.model_ran, t % s == 0, "step {t}");
        assert_eq!(
            (r.chunk_len, r.period, r.chunk_row),
            (k, s, t % s),
            "step {t}"
        );
        if t % s != 0 {
            assert_eq!(
                r.chunk,
                served[t - t % s].chunk,
                "between queries the chunk is reused"
            );
        }
    }
    // Step 3 is covered by the chunk of step 0 (row 3) and of step 3 (row 0), equal weights.
    for j in 0..a {
        let want = (served[0].chunk[3 * a + j] + served[3].chunk[j]) / 2.0;
        assert!((served[3].action[j] - want).abs() < 1e-5);
    }
    let health = client.health().unwrap();
    assert_eq!(health.get(Metric::ModelSteps), 3);
    // Out-of-range overrides are typed errors.
    client.start_episode(EpisodeOptions {
        chunk: Some(2),
        period: Some(3),
        ..Default::default()
    });
    ep.render(0);
    let views = ep.views();
    assert!(matches!(
        client.step(&ep.observation(&views, false)),
        Err(StepError::InvalidInput(_))
    ));
    client.start_episode(EpisodeOptions {
        chunk: Some(1000),
        ..Default::default()
    });
    assert!(matches!(
        client.step(&ep.observation(&views, false)),
        Err(StepError::InvalidInput(_))
    ));
}

#[test]
fn eight_concurrent_clients_get_their_own_sessions_actions() {
    let domain = unique_domain("eight");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "eight", &[]);
    let steps = 6u64;
    let run = |seed: u64| -> Vec<Vec<f32>> {
        let mut client = connect(&domain, "eight").unwrap();
        client.start_episode(EpisodeOptions {
            seed,
            period: Some(1),
            ..Default::default()
        });
        let mut ep = SyntheticEpisode::new(seed, proprio_dim());
        run_steps(&mut client, &mut ep, steps, false)
            .into_iter()
            .map(|r| r.action)
            .collect()
    };
    // Reference: each episode alone.
    let alone: Vec<Vec<Vec<f32>>> = (0..8).map(run).collect();
    let before = connect(&domain, "eight").unwrap().health().unwrap();
    // All eight at once (batched by the service).
    let together: Vec<Vec<Vec<f32>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..8).map(|seed| scope.spawn(move || run(seed))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (seed, (a, b)) in alone.iter().zip(&together).enumerate() {
        for (t, (x, y)) in a.iter().zip(b).enumerate() {
            for (u, v) in x.iter().zip(y) {
                assert!((u - v).abs() < 1e-4, "seed {seed} step {t}: {x:?} vs {y:?}");
            }
        }
    }
    // Different sessions really differ (so the comparison above means something).
    assert_ne!(alone[0][steps as usize - 1], alone[1][steps as usize - 1]);
    let after = connect(&domain, "eight").unwrap().health().unwrap();
    let runs = after.get(Metric::ModelRuns) - before.get(Metric::ModelRuns);
    let model_steps = after.get(Metric::ModelSteps) - before.get(Metric::ModelSteps);
    assert_eq!(model_steps, 8 * steps);
    assert!(
        runs < model_steps,
        "no batching happened: {runs} runs for {model_steps} steps"
    );
}

#[test]
fn a_killed_client_disturbs_no_other_and_its_session_is_released() {
    let domain = unique_domain("kill");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "kill", &[]);
    let mut victim = ClientProcess::spawn(CLIENT, &domain, "kill", 11, 0);
    for _ in 0..3 {
        assert!(victim.next_line().unwrap().starts_with("step "));
    }
    let mut client = connect(&domain, "kill").unwrap();
    let mut ep = SyntheticEpisode::new(4, proprio_dim());
    run_steps(&mut client, &mut ep, 2, false);
    assert_eq!(client.health().unwrap().get(Metric::OpenSessions), 2);
    victim.kill();
    run_steps(&mut client, &mut ep, 4, false);
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let h = client.health().unwrap();
        if h.get(Metric::OpenSessions) == 1 {
            assert_eq!(h.get(Metric::SessionsReleasedDead), 1);
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the dead client's session was not released"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    run_steps(&mut client, &mut ep, 2, false);
}

/// SIGKILLs the service and checks that the client's next step says ServiceGone.
fn kill_and_expect_service_gone(
    service: &mut ServiceProcess,
    client: &mut samtm_client::Client,
    ep: &mut SyntheticEpisode,
) {
    service.signal(libc::SIGKILL);
    service.wait_exit(Duration::from_secs(5)).unwrap();
    ep.render(client.next_step());
    let views = ep.views();
    let err = client.step(&ep.observation(&views, false)).unwrap_err();
    assert!(matches!(err, StepError::ServiceGone), "{err:?}");
}

#[test]
fn a_restarted_service_gives_a_typed_error_then_serves_again() {
    let domain = unique_domain("restart");
    let mut service = ServiceProcess::spawn(SERVICE, &domain, "restart", &[]);
    let mut client = connect(&domain, "restart").unwrap();
    let mut ep = SyntheticEpisode::new(6, proprio_dim());
    run_steps(&mut client, &mut ep, 2, false);
    kill_and_expect_service_gone(&mut service, &mut client, &mut ep);
    let _service = ServiceProcess::spawn(SERVICE, &domain, "restart", &[]);
    client.reconnect(Duration::from_secs(60)).unwrap();
    let served = run_steps(&mut client, &mut ep, 2, false);
    assert!(served[0].model_ran && served[0].step_index == 0);
}

/// Two clients of one process across a restart: A, which saw ServiceGone, tries to reconnect
/// before the service is back, B connects to the new service and goes, and A's old ports are
/// served again (session 24 saw such a reconnect time out beside the Python client; not
/// reproduced here).
#[test]
fn a_client_reconnects_after_a_failed_try_and_another_clients_visit() {
    let domain = unique_domain("restart2");
    let mut service = ServiceProcess::spawn(SERVICE, &domain, "restart2", &[]);
    let mut a = connect(&domain, "restart2").unwrap();
    let mut ep_a = SyntheticEpisode::new(6, proprio_dim());
    run_steps(&mut a, &mut ep_a, 2, false);
    kill_and_expect_service_gone(&mut service, &mut a, &mut ep_a);
    // A tries before the service is back; then B connects and goes (as a readiness probe
    // does); then A again.
    assert!(a.reconnect(Duration::from_millis(300)).is_err());
    let _service = ServiceProcess::spawn(SERVICE, &domain, "restart2", &[]);
    let mut b = connect(&domain, "restart2").unwrap();
    let mut ep_b = SyntheticEpisode::new(7, proprio_dim());
    run_steps(&mut b, &mut ep_b, 2, false);
    drop(b);
    a.reconnect(Duration::from_secs(20)).unwrap();
    let served = run_steps(&mut a, &mut ep_a, 2, false);
    assert!(served[0].model_ran && served[0].step_index == 0);
}

#[test]
fn prewakes_with_and_without_a_request_leave_serving_as_it_was() {
    let domain = unique_domain("prewake");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "prewake", &[]);
    let mut client = connect(&domain, "prewake").unwrap();
    let mut ep = SyntheticEpisode::new(8, proprio_dim());
    let plain = run_steps(&mut client, &mut ep, 3, false);
    // Pre-wakes that no request follows (the service spins, then sleeps again), then steps
    // each announced by one: the same answers, in order.
    for _ in 0..5 {
        client.prewake();
        std::thread::sleep(Duration::from_millis(3));
    }
    let mut ep = SyntheticEpisode::new(8, proprio_dim());
    client.start_episode(Default::default());
    let mut announced = Vec::new();
    for _ in 0..3 {
        client.prewake();
        announced.extend(run_steps(&mut client, &mut ep, 1, false));
    }
    for (a, b) in plain.iter().zip(&announced) {
        assert_eq!(a.step_index, b.step_index);
        assert_eq!(a.chunk, b.chunk);
    }
    assert!(client.health().is_ok());
}

#[test]
fn sigterm_stops_the_service_cleanly() {
    let domain = unique_domain("term");
    let mut service = ServiceProcess::spawn(SERVICE, &domain, "term", &[]);
    let mut client = connect(&domain, "term").unwrap();
    let mut ep = SyntheticEpisode::new(7, proprio_dim());
    run_steps(&mut client, &mut ep, 1, false);
    service.signal(libc::SIGTERM);
    let status = service
        .wait_exit(Duration::from_secs(5))
        .expect("service did not stop on SIGTERM");
    assert!(status.success(), "{status:?}");
    assert!(matches!(client.health(), Err(StepError::ServiceGone)));
}

#[test]
fn bad_input_gets_typed_errors() {
    let domain = unique_domain("bad");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "bad", &["--wait-mode", "poll"]);
    let mut client = connect(&domain, "bad").unwrap();
    let mut ep = SyntheticEpisode::new(8, proprio_dim());
    ep.render(0);
    let views = ep.views();
    // One view where the model takes two.
    let one = &views[..1];
    assert!(matches!(
        client.step(&ep.observation(one, false)),
        Err(StepError::InvalidInput(_))
    ));
    // No mask on the external view of a mask-sampling checkpoint.
    let mut no_mask = views;
    no_mask[0].segmentation = None;
    assert!(matches!(
        client.step(&ep.observation(&no_mask, false)),
        Err(StepError::MasksRequired(_))
    ));
    // Wrong proprio length.
    let obs = samtm_client::Observation {
        views: &views,
        proprio: &[0.0; 3],
        task: Default::default(),
        want_tracks: false,
    };
    assert!(matches!(client.step(&obs), Err(StepError::InvalidInput(_))));
    // The wrist view needs no mask (grid) and a good step still works afterwards.
    let mut no_wrist_mask = views;
    no_wrist_mask[1].segmentation = None;
    assert!(
        client
            .step(&ep.observation(&no_wrist_mask, false))
            .unwrap()
            .model_ran
    );
}

/// Fills a loan with the episode's current step.
fn fill_in_place(loan: &mut samtm_client::StepLoan<'_>, ep: &SyntheticEpisode) {
    let views = ep.views();
    for (i, view) in views.iter().enumerate() {
        loan.rgb_mut(i).unwrap().copy_from_slice(view.rgb);
        let seg = loan.segmentation_mut(i).unwrap().expect("shape has masks");
        seg.copy_from_slice(view.segmentation.unwrap());
    }
    loan.set_proprio(ep.observation(&views, false).proprio)
        .unwrap();
}

#[test]
fn a_step_filled_in_place_serves_what_the_copied_step_serves() {
    let domain = unique_domain("inplace");
    let _service = ServiceProcess::spawn(SERVICE, &domain, "inplace", &[]);
    let mut copied = connect(&domain, "inplace").unwrap();
    let mut in_place = connect(&domain, "inplace").unwrap();
    for c in [&mut copied, &mut in_place] {
        c.start_episode(EpisodeOptions {
            seed: 5,
            ..EpisodeOptions::default()
        });
    }
    let mut ep = SyntheticEpisode::new(3, proprio_dim());
    let specs = ep.views().map(|v| v.spec());
    let shape = samtm_client::StepShape {
        views: &specs,
        proprio_len: proprio_dim(),
        task: samtm_client::TaskSpec::None,
        want_tracks: true,
    };
    let mut served = StepResult::default();
    // Sequential steps (never batched together); later loans reuse chunks holding earlier
    // frames, which the fill overwrites.
    for t in 0..6 {
        ep.render(t);
        let views = ep.views();
        let want = copied.step(&ep.observation(&views, true)).unwrap();
        let mut loan = in_place.loan_step(&shape).unwrap();
        fill_in_place(&mut loan, &ep);
        loan.send(&mut served).unwrap();
        assert_eq!(served.step_index, t);
        assert_eq!(served.action, want.action, "step {t}");
        assert_eq!(served.chunk, want.chunk, "step {t}");
        assert_eq!(served.tracks, want.tracks, "step {t}");
    }
    // A dropped loan is not a step; shape mismatches are typed errors.
    drop(in_place.loan_step(&shape).unwrap());
    assert_eq!(in_place.next_step(), 6);
    let mut loan = in_place.loan_step(&shape).unwrap();
    assert!(matches!(loan.rgb_mut(2), Err(StepError::InvalidInput(_))));
    assert!(matches!(
        loan.set_proprio(&[0.0; 2]),
        Err(StepError::InvalidInput(_))
    ));
    assert!(matches!(
        loan.set_task(samtm_client::Task::Text("pull")),
        Err(StepError::InvalidInput(_))
    ));
    let bad_views = [samtm_client::ViewSpec {
        width: 0,
        ..specs[0]
    }];
    let bad = samtm_client::StepShape {
        views: &bad_views,
        ..shape
    };
    drop(loan);
    assert!(matches!(
        in_place.loan_step(&bad),
        Err(StepError::InvalidInput(_))
    ));
}
