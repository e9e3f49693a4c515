//! Zero-copy proof up to the network's input: the real candle engine, on a checkpoint loaded
//! from files, serves a client over shared memory (service in a thread of this process, client
//! in another). The test fails on allocations of one view's f32 input or more per model step
//! (a copy of the input, or of its unfolding into patches, at the network; on more than 2 of
//! 20 steps, see below), and on a preprocessing read of a view outside the request's shared
//! memory (a copy of the payload before the preprocessing). Its own binary: the allocation counters are process-wide.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use samtm_client::{Client, ClientConfig, ClientWait, EpisodeOptions, Observation, StepResult};
use samtm_models::PolicyHistory;
use samtm_service::candle_engine::CandleEngine;
use samtm_service::{
    BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings, Server,
    ServiceConfig, WaitMode,
};
use samtm_tests::alloc_count::{self, Counting};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The candle engine, recording after each batch where its preprocessing read the views.
struct Probe {
    engine: CandleEngine,
    sources: Arc<Mutex<Vec<(usize, usize)>>>,
}

impl Probe {
    fn record(&self) {
        let mut s = self.sources.lock().unwrap();
        s.clear();
        s.extend_from_slice(self.engine.input_sources());
    }
}

impl Engine for Probe {
    type State = PolicyHistory;

    fn spec(&self) -> &EngineSpec {
        self.engine.spec()
    }

    fn run(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [PolicyHistory],
        out: &mut BatchOutput,
    ) -> Result<EngineTimings, EngineError> {
        let t = self.engine.run(inputs, states, out);
        self.record();
        t
    }

    fn observe(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [PolicyHistory],
    ) -> Result<EngineTimings, EngineError> {
        let t = self.engine.observe(inputs, states);
        self.record();
        t
    }
}

/// Address ranges of this process's mappings of files in /dev/shm whose name holds `tag`.
fn shm_mappings(tag: &str) -> Vec<(usize, usize)> {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap();
    maps.lines()
        .filter(|l| l.contains("/dev/shm/") && l.contains(tag))
        .filter_map(|l| {
            let (a, b) = l.split_whitespace().next()?.split_once('-')?;
            Some((
                usize::from_str_radix(a, 16).ok()?,
                usize::from_str_radix(b, 16).ok()?,
            ))
        })
        .collect()
}

#[test]
fn the_candle_engine_reads_the_views_in_shared_memory_and_copies_no_payload() {
    let domain = samtm_tests::unique_domain("zcc");
    let engine = CandleEngine::load(samtm_tests::checkpoint(), candle_core::Device::Cpu).unwrap();
    let side = engine.config().image_size as u32;
    let sources = Arc::new(Mutex::new(Vec::new()));
    let probe = Probe {
        engine,
        sources: sources.clone(),
    };
    let config = ServiceConfig {
        name: "zcc".into(),
        domain: Some(domain.clone()),
        wait_mode: WaitMode::Blocking,
        ..ServiceConfig::default()
    };
    let (tx, rx) = std::sync::mpsc::channel();
    let server = std::thread::spawn(move || {
        let mut server = Server::new(config, probe).unwrap();
        tx.send(server.stop_flag()).unwrap();
        server.serve().unwrap();
    });
    let stop = rx.recv().unwrap();

    let px = (side * side) as usize;
    // Different content per view, with a gripper (class 1) and objects in the masks.
    let rgb: [Vec<u8>; 2] = [
        (0..px * 3).map(|i| (i % 251) as u8).collect(),
        (0..px * 3).map(|i| (i % 241) as u8).collect(),
    ];
    let seg: [Vec<u8>; 2] = [
        (0..px).map(|i| (i % 4) as u8).collect(),
        (0..px).map(|i| (i % 3) as u8).collect(),
    ];
    let views = samtm_tests::external_and_wrist(side, &rgb, &seg);
    let proprio = vec![0.1f32; samtm_tests::proprio_dim_of(&None)];
    let payload = 2 * (px * 3 + px) + proprio.len() * 4;
    let obs = Observation {
        views: &views,
        proprio: &proprio,
        task: Default::default(),
        want_tracks: false,
    };
    let mut client = Client::connect(ClientConfig {
        name: "zcc".into(),
        domain: Some(domain.clone()),
        connect_timeout: Duration::from_secs(20),
        wait: ClientWait::Blocking,
        initial_request_bytes: payload,
        ..ClientConfig::default()
    })
    .unwrap();
    // Every step runs the planner and policy (period 1): each one preprocesses both views.
    client.start_episode(EpisodeOptions {
        period: Some(1),
        ..Default::default()
    });
    let mut out = StepResult::default();
    for _ in 0..6 {
        client.step_into(&obs, &mut out).unwrap();
    }
    // The network's input in f32 (one view: 196 kB), a copy of it, or its unfolding into
    // patches (the same size) is at least one view's f32 input; the activations the candle
    // graph allocates per op are smaller at these sizes (the largest, the policy's attention
    // scratch, 150 kB), so that is the threshold. A copy of the RGB8 bytes before the
    // preprocessing (49 kB, the size of some activations) is caught by where the
    // preprocessing reads: inside the request's shared memory.
    //
    // Counted step by step: a copy per request shows on every step. A few one-off allocations
    // of that size are not per request and are allowed on at most 2 of the 20 steps: a rayon
    // thread's first GEMM sets up its 1 MiB cache slab, and a reply slower than the client's
    // 100 ms liveness interval (a loaded machine) makes the client list the domain's nodes.
    let view_f32 = px * 3 * 4;
    let steps = 20;
    let mut outside = Vec::new();
    let mut copied_on = Vec::new();
    for step in 0..steps {
        alloc_count::start(view_f32);
        client.step_into(&obs, &mut out).unwrap();
        let counted = alloc_count::stop();
        if counted.large > 0 {
            copied_on.push((step, counted));
        }
        let maps = shm_mappings(&domain);
        let read = sources.lock().unwrap().clone();
        assert_eq!(read.len(), 2, "one source range per view");
        for &(at, len) in &read {
            if !maps.iter().any(|&(a, b)| at >= a && at + len <= b) {
                outside.push((at, len, maps.clone()));
            }
        }
    }
    assert_eq!(out.action.len(), 7);
    assert!(out.action.iter().all(|a| a.is_finite()));
    stop.store(true, Ordering::Relaxed);
    server.join().unwrap();
    assert!(
        outside.is_empty(),
        "preprocessing read views outside the request's shared memory: {:?}",
        outside.first()
    );
    assert!(
        copied_on.len() <= 2,
        "allocations of >= {view_f32} bytes on {} of {steps} model steps: {copied_on:?}",
        copied_on.len()
    );
}
