//! Zero-copy proof: a counting global allocator fails a test if the service path (or the
//! client) allocates a payload-sized buffer per request. The service runs in a thread of this
//! process, the client in another; they talk over shared memory. First with the no-op engine
//! (the transport alone), then with the real candle engine on a checkpoint loaded from files,
//! where the preprocessing must also read every view inside the request's shared memory.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use samtm_client::{
    Client, ClientConfig, ClientWait, EpisodeOptions, Observation, StepResult, View,
};
use samtm_models::PolicyHistory;
use samtm_service::candle_engine::CandleEngine;
use samtm_service::{
    BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings, NoopEngine, Server,
    ServiceConfig, WaitMode,
};
use samtm_shm_schemas::ViewRole;

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static THRESHOLD: AtomicUsize = AtomicUsize::new(usize::MAX);
static LARGE: AtomicUsize = AtomicUsize::new(0);
static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call to the system allocator unchanged; only counts.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        // SAFETY: same contract as our caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as our caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// The first sizes counted, for the failure message.
static SEEN: [AtomicUsize; 16] = [const { AtomicUsize::new(0) }; 16];

fn note(size: usize) {
    if COUNTING.load(Ordering::Relaxed) {
        LARGEST.fetch_max(size, Ordering::Relaxed);
        if size >= THRESHOLD.load(Ordering::Relaxed) && !on_the_reaper() {
            let i = LARGE.fetch_add(1, Ordering::Relaxed);
            if i < SEEN.len() {
                SEEN[i].store(size, Ordering::Relaxed);
            }
        }
    }
}

/// Whether this is the service's dead-node watcher: a periodic directory listing on its own
/// thread (housekeeping, not per request, its size set by the stale nodes of other tests).
fn on_the_reaper() -> bool {
    thread_local!(static REAPER: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) });
    REAPER.with(|r| match r.get() {
        Some(v) => v,
        None => {
            // Set before asking, so an allocation while asking sees an answer.
            r.set(Some(false));
            let v = std::thread::current().name() == Some("samtm-reaper");
            r.set(Some(v));
            v
        }
    })
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The two tests share the counters: one at a time.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

#[test]
fn no_payload_sized_allocation_per_request() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    LARGE.store(0, Ordering::Relaxed);
    LARGEST.store(0, Ordering::Relaxed);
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
    let views = [
        View {
            role: ViewRole::External,
            width: side,
            height: side,
            rgb: &rgb[0],
            segmentation: Some(&seg[0]),
        },
        View {
            role: ViewRole::Wrist,
            width: side,
            height: side,
            rgb: &rgb[1],
            segmentation: Some(&seg[1]),
        },
    ];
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
    THRESHOLD.store(payload / 4, Ordering::Relaxed);
    COUNTING.store(true, Ordering::Relaxed);
    for _ in 0..300 {
        client.step_into(&obs, &mut out).unwrap();
    }
    COUNTING.store(false, Ordering::Relaxed);
    assert_eq!(out.action.len(), 7);
    // The no-op engine's chunk row j is proprio + j: the service really served this step.
    assert_eq!((out.chunk[0], out.chunk[7]), (0.5, 1.5));
    stop.store(true, Ordering::Relaxed);
    server.join().unwrap();
    let largest = LARGEST.load(Ordering::Relaxed);
    assert_eq!(
        LARGE.load(Ordering::Relaxed),
        0,
        "allocations of >= {} bytes (payload {payload}) during 300 requests; largest {largest}",
        payload / 4
    );
    assert!(largest < payload / 4);
}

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
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    LARGE.store(0, Ordering::Relaxed);
    LARGEST.store(0, Ordering::Relaxed);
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
    let views = [
        View {
            role: ViewRole::External,
            width: side,
            height: side,
            rgb: &rgb[0],
            segmentation: Some(&seg[0]),
        },
        View {
            role: ViewRole::Wrist,
            width: side,
            height: side,
            rgb: &rgb[1],
            segmentation: Some(&seg[1]),
        },
    ];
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
    let view_f32 = px * 3 * 4;
    THRESHOLD.store(view_f32, Ordering::Relaxed);
    COUNTING.store(true, Ordering::Relaxed);
    let mut outside = Vec::new();
    for _ in 0..20 {
        client.step_into(&obs, &mut out).unwrap();
        COUNTING.store(false, Ordering::Relaxed);
        let maps = shm_mappings(&domain);
        let read = sources.lock().unwrap().clone();
        assert_eq!(read.len(), 2, "one source range per view");
        for &(at, len) in &read {
            if !maps.iter().any(|&(a, b)| at >= a && at + len <= b) {
                outside.push((at, len, maps.clone()));
            }
        }
        COUNTING.store(true, Ordering::Relaxed);
    }
    COUNTING.store(false, Ordering::Relaxed);
    assert_eq!(out.action.len(), 7);
    assert!(out.action.iter().all(|a| a.is_finite()));
    stop.store(true, Ordering::Relaxed);
    server.join().unwrap();
    assert!(
        outside.is_empty(),
        "preprocessing read views outside the request's shared memory: {:?}",
        outside.first()
    );
    let largest = LARGEST.load(Ordering::Relaxed);
    assert_eq!(
        LARGE.load(Ordering::Relaxed),
        0,
        "payload-sized allocations (>= {view_f32} bytes) during 20 model steps; largest \
         {largest}; the first: {:?}",
        SEEN.iter()
            .map(|s| s.load(Ordering::Relaxed))
            .collect::<Vec<_>>()
    );
}
