//! A warm `sample_view` call allocates nothing (the service calls it per request).
#![allow(clippy::unwrap_used)]
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use samtm_sampler::{LabelMap, Sampler, SamplingConfig, Scratch, ViewRole};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Only the test's own thread counts: libtest's main thread allocates at any time (it failed
    // this test once in CI with 4 allocations that were not the sampler's).
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

// SAFETY: forwards to the system allocator unchanged; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.try_with(Cell::get).unwrap_or(false) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn warm_calls_do_not_allocate() {
    let (w, h) = (128usize, 128usize);
    let mut labels = vec![0u8; w * h];
    for (i, l) in labels.iter_mut().enumerate() {
        let (x, y) = (i % w, i / w);
        *l = if x < 40 && y < 40 {
            1
        } else if y > 100 {
            3 // no tool (2): exercises redistribution
        } else {
            0
        };
    }
    let sampler = Sampler::new(SamplingConfig::pull_cube_tool()).unwrap();
    let map = LabelMap::new(&labels, w, h).unwrap();
    let mut scratch = Scratch::new();
    let mut xy = vec![0.0f32; 64];
    let mut cls = vec![0u8; 32];
    sampler
        .sample_view(ViewRole::External, &map, 0, &mut scratch, &mut xy, &mut cls)
        .unwrap();
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTING.with(|c| c.set(true));
    for seed in 1..50 {
        sampler
            .sample_view(
                ViewRole::External,
                &map,
                seed,
                &mut scratch,
                &mut xy,
                &mut cls,
            )
            .unwrap();
        sampler
            .sample_view(ViewRole::Wrist, &map, seed, &mut scratch, &mut xy, &mut cls)
            .unwrap();
    }
    COUNTING.with(|c| c.set(false));
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed) - before, 0);
}
