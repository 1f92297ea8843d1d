//! Heap traffic of the per-step path, measured with a counting global allocator (this test
//! binary only). What it shows, for every backend in the build: after warm-up each step
//! makes the same allocations, and the heap in use does not grow over 100 steps (nothing
//! accumulates on the robot). It also prints allocations and bytes per step: tract
//! allocates every intermediate tensor on each run, so the step is not allocation-free
//! (README, "Runtime targets").

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering::Relaxed};
use std::sync::Mutex;

use monolift_converter::package::{package, PackageOptions};
use monolift_converter::proto;
use monolift_integration::{backends, trained_export};
use monolift_runtime::artifact::Artifact;
use monolift_runtime::backend::BackendOptions;
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy};

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);
static LIVE: AtomicI64 = AtomicI64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Relaxed);
        BYTES.fetch_add(l.size() as u64, Relaxed);
        LIVE.fetch_add(l.size() as i64, Relaxed);
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        LIVE.fetch_sub(l.size() as i64, Relaxed);
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Relaxed);
        BYTES.fetch_add(new as u64, Relaxed);
        LIVE.fetch_add(new as i64 - l.size() as i64, Relaxed);
        System.realloc(p, l, new)
    }
}

#[global_allocator]
static A: Counting = Counting;

/// The counters are process-wide: one measurement at a time.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

#[test]
fn the_step_reaches_a_steady_state_heap() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    trained_export(dir, "trikd");
    let artifact = dir.join("artifact");
    package(
        &dir.join("joint.onnx"),
        &artifact,
        &PackageOptions { git_commit: "test".into(), max_bytes: proto::DEFAULT_MAX_BYTES, target: monolift_converter::package::Target::Student },
    )
    .unwrap();
    let art = Artifact::load(&artifact).unwrap();
    let frames: Vec<Frame> = (0..8u8)
        .map(|i| Frame::new(16, 16, (0..16 * 16 * 3).map(|j| ((j as u32 * 13 + i as u32 * 29) % 256) as u8).collect()))
        .collect();
    let _g = ONE_AT_A_TIME.lock().unwrap();
    for kind in backends() {
        for mode in [Mode::Streaming, Mode::Full] {
            let mut p = Policy::new(&art, "reach the red block", kind, mode, &BackendOptions::default()).unwrap();
            for fr in frames.iter().cycle().take(20) {
                p.step(fr).unwrap(); // warm-up: the window fills, every buffer is sized
            }
            let mut per_step = Vec::with_capacity(100);
            let live0 = LIVE.load(Relaxed);
            for fr in frames.iter().cycle().take(100) {
                let (a0, b0) = (ALLOCS.load(Relaxed), BYTES.load(Relaxed));
                let out = p.step(fr).unwrap();
                assert!(out.mean.iter().all(|x| x.is_finite()));
                drop(out);
                per_step.push((ALLOCS.load(Relaxed) - a0, BYTES.load(Relaxed) - b0));
            }
            let growth = LIVE.load(Relaxed) - live0;
            let (lo, hi) = (per_step.iter().map(|s| s.0).min().unwrap(), per_step.iter().map(|s| s.0).max().unwrap());
            let bytes = per_step.iter().map(|s| s.1).sum::<u64>() / per_step.len() as u64;
            eprintln!("{kind:?} {mode:?}: {lo}..{hi} allocations per step, {bytes} bytes per step, live heap {growth:+} bytes over 100 steps");
            assert!(growth.abs() <= 256, "{kind:?} {mode:?}: the heap in use grew by {growth} bytes over 100 steps");
            assert!(hi - lo <= hi / 10 + 2, "{kind:?} {mode:?}: allocations per step vary from {lo} to {hi}");
        }
    }
}
