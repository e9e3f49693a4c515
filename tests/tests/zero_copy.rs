//! Zero-copy proof, the transport alone: a counting global allocator fails the test if the
//! service path (or the client) allocates a payload-sized buffer per request. The service
//! (`Server<NoopEngine>`) runs in a thread of this process, the client in another; they talk
//! over shared memory. `zero_copy_candle.rs` does the same with the real candle engine.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::sync::atomic::Ordering;
use std::time::Duration;

use samtm_client::{Client, ClientConfig, ClientWait, EpisodeOptions, Observation, StepResult};
use samtm_service::{NoopEngine, Server, ServiceConfig, WaitMode};
use samtm_tests::alloc_count::{self, Counting};

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn no_payload_sized_allocation_per_request() {
    let domain = samtm_tests::unique_domain("zc");
    let mut spec = NoopEngine::default_spec();
    spec.proprio_dim = 9;
    let config = ServiceConfig {
        name: "zc".into(),
        domain: Some(domain.clone()),
        wait_mode: WaitMode::Blocking,
        ..ServiceConfig::default()
    };
    let (tx, rx) = std::sync::mpsc::channel();
    let server = std::thread::spawn(move || {
        let mut server = Server::new(config, NoopEngine::new(spec)).unwrap();
        tx.send(server.stop_flag()).unwrap();
        server.serve().unwrap();
    });
    let stop = rx.recv().unwrap();

    let side = 128u32;
    let px = (side * side) as usize;
    let rgb = [vec![90u8; px * 3], vec![30u8; px * 3]];
    let seg = [vec![1u8; px], vec![2u8; px]];
    let views = samtm_tests::external_and_wrist(side, &rgb, &seg);
    let payload = 2 * (px * 3 + px) + 9 * 4;
    let obs = Observation {
        views: &views,
        proprio: &[0.5; 9],
        task: Default::default(),
        want_tracks: false,
    };
    let mut client = Client::connect(ClientConfig {
        name: "zc".into(),
        domain: Some(domain),
        connect_timeout: Duration::from_secs(10),
        wait: ClientWait::Blocking,
        initial_request_bytes: payload,
        ..ClientConfig::default()
    })
    .unwrap();
    // Every other step runs the (no-op) model, the rest are answered from the chunks.
    client.start_episode(EpisodeOptions {
        period: Some(2),
        ..Default::default()
    });
    let mut out = StepResult::default();
    for _ in 0..50 {
        client.step_into(&obs, &mut out).unwrap();
    }
    alloc_count::start(payload / 4);
    for _ in 0..300 {
        client.step_into(&obs, &mut out).unwrap();
    }
    let counted = alloc_count::stop();
    assert_eq!(out.action.len(), 7);
    // The no-op engine's chunk row j is proprio + j: the service really served this step.
    assert_eq!((out.chunk[0], out.chunk[7]), (0.5, 1.5));
    stop.store(true, Ordering::Relaxed);
    server.join().unwrap();
    assert_eq!(
        counted.large,
        0,
        "allocations of >= {} bytes (payload {payload}) during 300 requests: {counted:?}",
        payload / 4
    );
    assert!(counted.largest < payload / 4);
}
