//! Heap traffic of the per-step path, measured with a counting global allocator over the
//! recycling allocator monolift-run installs (`monolift_runtime::recycle`). What it shows,
//! for every backend in the build: after warm-up each step makes the same allocator calls,
//! the heap in use does not grow over 100 steps (nothing accumulates on the robot), and
//! none of those calls reaches the system allocator: tract allocates every node's output
//! tensor on each run, and every one of them is a recycled block (README, "Runtime
//! targets").

use std::alloc::{GlobalAlloc, Layout};
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering::Relaxed};
use std::sync::Mutex;

use monolift_artifact::Artifact;
use monolift_converter::package::{package, PackageOptions};
use monolift_converter::proto;
use monolift_integration::{backends, trained_export};
use monolift_runtime::backend::BackendOptions;
use monolift_runtime::frame::Frame;
use monolift_runtime::policy::{Mode, Policy};
use monolift_runtime::recycle::{system_allocations, Recycling};

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);
static LIVE: AtomicI64 = AtomicI64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Relaxed);
        BYTES.fetch_add(l.size() as u64, Relaxed);
        LIVE.fetch_add(l.size() as i64, Relaxed);
        Recycling.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        LIVE.fetch_sub(l.size() as i64, Relaxed);
        Recycling.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Relaxed);
        BYTES.fetch_add(new as u64, Relaxed);
        LIVE.fetch_add(new as i64 - l.size() as i64, Relaxed);
        Recycling.realloc(p, l, new)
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
        &PackageOptions {
            git_commit: "test".into(),
            max_bytes: proto::DEFAULT_MAX_BYTES,
            target: monolift_converter::package::Deploy::Student,
        },
    )
    .unwrap();
    let art = Artifact::load(&artifact).unwrap();
    let frames: Vec<Frame> = (0..8u8)
        .map(|i| {
            Frame::new(
                16,
                16,
                (0..16 * 16 * 3)
                    .map(|j| ((j as u32 * 13 + i as u32 * 29) % 256) as u8)
                    .collect(),
            )
        })
        .collect();
    let _g = ONE_AT_A_TIME.lock().unwrap();
    for kind in backends() {
        for (mode, threads) in [(Mode::Streaming, 1), (Mode::Full, 1), (Mode::Streaming, 2)] {
            let mut p = Policy::new(
                &art,
                "reach the red block",
                kind,
                mode,
                &BackendOptions::with_threads(threads),
            )
            .unwrap();
            monolift_runtime::recycle::start(); // as monolift-run does once the policy is loaded
                                                // One loop, the same body for warm-up and measurement: 20 steps fill the window
                                                // and size every buffer, the next 100 are measured.
            let mut per_step = Vec::with_capacity(120);
            let (mut live0, mut sys0) = (0, 0);
            for (i, fr) in frames.iter().cycle().take(120).enumerate() {
                if i == 20 {
                    (live0, sys0) = (LIVE.load(Relaxed), system_allocations());
                }
                let (a0, b0) = (ALLOCS.load(Relaxed), BYTES.load(Relaxed));
                let out = p.step(fr).unwrap();
                assert!(out.mean.iter().all(|x| x.is_finite()));
                drop(out);
                per_step.push((ALLOCS.load(Relaxed) - a0, BYTES.load(Relaxed) - b0));
            }
            let per_step = &per_step[20..];
            let growth = LIVE.load(Relaxed) - live0;
            let system = system_allocations() - sys0;
            let (lo, hi) = (
                per_step.iter().map(|s| s.0).min().unwrap(),
                per_step.iter().map(|s| s.0).max().unwrap(),
            );
            let bytes = per_step.iter().map(|s| s.1).sum::<u64>() / per_step.len() as u64;
            eprintln!("{kind:?} {mode:?} {threads} thread(s): {lo}..{hi} allocator calls per step, {bytes} bytes per step, live heap {growth:+} bytes over 100 steps, {system} system allocations");
            assert_eq!(system, 0, "{kind:?} {mode:?} {threads} thread(s): {system} allocations reached the system allocator after warm-up");
            assert!(
                growth.abs() <= 256,
                "{kind:?} {mode:?}: the heap in use grew by {growth} bytes over 100 steps"
            );
            assert!(
                hi - lo <= hi / 10 + 2,
                "{kind:?} {mode:?}: allocations per step vary from {lo} to {hi}"
            );
        }
    }
}
