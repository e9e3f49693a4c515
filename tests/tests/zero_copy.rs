//! Zero-copy proof: a counting global allocator fails the test if the service path (or the
//! client) allocates a payload-sized buffer per request. The service (`Server<NoopEngine>`)
//! runs in a thread of this process, the client in another; they talk over shared memory.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use samtm_client::{
    Client, ClientConfig, ClientWait, EpisodeOptions, Observation, StepResult, View,
};
use samtm_service::{NoopEngine, Server, ServiceConfig, WaitMode};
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

fn note(size: usize) {
    if COUNTING.load(Ordering::Relaxed) {
        LARGEST.fetch_max(size, Ordering::Relaxed);
        if size >= THRESHOLD.load(Ordering::Relaxed) {
            LARGE.fetch_add(1, Ordering::Relaxed);
        }
    }
}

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
