//! Open defects found by the reliability work, one test each, over a real service process.
//! They fail until the service is fixed; `docs/reliability.md` ("Open defects") describes each
//! bug and its fix.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

mod reliability_support;

use std::time::{Duration, Instant};

use reliability_support::*;
use samtm_client::{Observation, StepError, Task};
use samtm_shm_schemas::client_to_service::FLAG_EPISODE_START;
use samtm_shm_schemas::{RequestHeader, RequestKind, Status};
use samtm_tests::{connect, proprio_dim, unique_domain, SyntheticEpisode};

/// D1: an episode starting at a step index near `u64::MAX` overflows `start + k` in the
/// ensembler (and `last_step + 1` in the session table); with overflow checks (every dev and
/// test build) the service panics and every client loses it.
#[test]
fn d1_a_step_index_near_u64_max_is_answered_and_does_not_crash_the_service() {
    let domain = unique_domain("d1");
    let mut service = ReadyService::start(&domain, "d1", &[]);
    let raw = RawClient::connect(&domain, "d1");
    let mut ep = SyntheticEpisode::new(1, proprio_dim());
    ep.render(0);
    let (mut header, slice) = synthetic_request(&ep);
    header.session_id = 77;
    header.flags = FLAG_EPISODE_START;
    header.step_index = u64::MAX - 1;
    let answer = raw.request(header, &slice, Duration::from_secs(10));
    let crashed = service.wait_exit(Duration::from_millis(500));
    assert!(
        crashed.is_none(),
        "the service died ({crashed:?}) on step_index {}",
        header.step_index
    );
    let (status, message) = answer.expect("no answer to a step near u64::MAX");
    assert!(Status::from_u32(status).is_some(), "{status} {message}");
    let health = RequestHeader {
        kind: RequestKind::Health as u32,
        ..RequestHeader::default()
    };
    assert_eq!(
        raw.request(health, &[], Duration::from_secs(5))
            .map(|a| a.0),
        Some(Status::Ok as u32)
    );
}

/// D2: a task embedding of the wrong length passes validation and fails only inside the
/// engine, for the whole batch: the sender gets `Internal` instead of `InvalidInput`, and every
/// other session batched with it gets `Internal` too (and loses its policy history).
#[test]
fn d2_a_wrong_task_embedding_is_invalid_input_and_fails_no_other_session() {
    let domain = unique_domain("d2");
    let _service = ReadyService::start(&domain, "d2", &[]);
    let bad_step = |client: &mut samtm_client::Client, ep: &mut SyntheticEpisode| {
        ep.render(client.next_step());
        let views = ep.views();
        let obs = Observation {
            views: &views,
            proprio: &ep_proprio(),
            task: Task::Embedding(&[0.5; 3]),
            want_tracks: false,
        };
        client.step(&obs)
    };
    // The sender alone: a typed InvalidInput.
    let mut bad = connect(&domain, "d2").unwrap();
    let mut bad_ep = SyntheticEpisode::new(5, proprio_dim());
    let alone = bad_step(&mut bad, &mut bad_ep);
    assert!(
        matches!(alone, Err(StepError::InvalidInput(_))),
        "wrong embedding length answered with {alone:?}"
    );

    // A good client stepping while the bad one keeps sending: none of its steps may fail.
    let stop = std::sync::atomic::AtomicBool::new(false);
    let good_errors = std::thread::scope(|scope| {
        let good = scope.spawn(|| {
            let mut client = connect(&domain, "d2").unwrap();
            client.start_episode(samtm_client::EpisodeOptions {
                period: Some(1),
                ..Default::default()
            });
            let mut ep = SyntheticEpisode::new(6, proprio_dim());
            let mut errors = Vec::new();
            let end = Instant::now() + Duration::from_secs(5);
            while Instant::now() < end {
                ep.render(client.next_step());
                let views = ep.views();
                if let Err(e) = client.step(&ep.observation(&views, false)) {
                    errors.push(e.to_string());
                }
            }
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            errors
        });
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            bad.start_episode(Default::default());
            let _ = bad_step(&mut bad, &mut bad_ep);
        }
        good.join().unwrap()
    });
    assert!(
        good_errors.is_empty(),
        "{} steps of a good client failed, e.g. {:?}",
        good_errors.len(),
        good_errors.first()
    );
}

fn ep_proprio() -> Vec<f32> {
    vec![0.1; proprio_dim()]
}
