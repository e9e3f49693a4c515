//! A counting global allocator for the zero-copy tests: each test binary declares
//! `#[global_allocator] static GLOBAL: Counting = Counting;` and counts, between `start` and
//! `stop`, the allocations of at least a threshold. One test per binary: the counters are
//! process-wide, and another test's threads (a model worker still starting or stopping) would
//! be counted too.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Forwards to the system allocator, counting large allocations while counting is on.
#[derive(Debug)]
pub struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static THRESHOLD: AtomicUsize = AtomicUsize::new(usize::MAX);
static LARGE: AtomicUsize = AtomicUsize::new(0);
static LARGEST: AtomicUsize = AtomicUsize::new(0);
/// The first sizes counted, for the failure message.
static SEEN: [AtomicUsize; 16] = [const { AtomicUsize::new(0) }; 16];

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

/// Whether this is the service's dead-node watcher: a periodic directory listing on its own
/// thread (housekeeping, not per request, its size set by the stale nodes of other tests).
fn on_the_reaper() -> bool {
    thread_local!(static REAPER: Cell<Option<bool>> = const { Cell::new(None) });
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

fn note(size: usize) {
    if COUNTING.load(Ordering::Relaxed) && !on_the_reaper() {
        LARGEST.fetch_max(size, Ordering::Relaxed);
        if size >= THRESHOLD.load(Ordering::Relaxed) {
            let i = LARGE.fetch_add(1, Ordering::Relaxed);
            if let Some(s) = SEEN.get(i) {
                s.store(size, Ordering::Relaxed);
            }
        }
    }
}

/// Starts counting allocations of at least `threshold` bytes (from zero).
pub fn start(threshold: usize) {
    LARGE.store(0, Ordering::Relaxed);
    LARGEST.store(0, Ordering::Relaxed);
    THRESHOLD.store(threshold, Ordering::Relaxed);
    COUNTING.store(true, Ordering::Relaxed);
}

/// Pauses counting (keeps the counts); `resume` goes on.
pub fn pause() {
    COUNTING.store(false, Ordering::Relaxed);
}

/// Goes on counting after `pause`.
pub fn resume() {
    COUNTING.store(true, Ordering::Relaxed);
}

/// What was counted.
#[derive(Debug)]
pub struct Counted {
    /// Allocations of at least the threshold.
    pub large: usize,
    /// The largest allocation.
    pub largest: usize,
    /// The sizes of the first large ones.
    pub first: Vec<usize>,
}

/// Stops counting and returns the counts.
pub fn stop() -> Counted {
    COUNTING.store(false, Ordering::Relaxed);
    let large = LARGE.load(Ordering::Relaxed);
    Counted {
        large,
        largest: LARGEST.load(Ordering::Relaxed),
        first: SEEN
            .iter()
            .take(large)
            .map(|s| s.load(Ordering::Relaxed))
            .collect(),
    }
}
