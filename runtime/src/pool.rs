//! A small fork-join pool whose workers spin briefly between jobs, for the convolutions and
//! matrix products the runtime runs itself (the ops of `crate::ops`). It holds no tract or
//! CPU-specific code, so it builds without the `tract` feature and runs under Miri.
//!
//! A policy step is a few dozen parallel operations separated by short serial ones
//! (normalisations, reshapes). A pool whose workers go to sleep after each job pays a
//! futex wake-up, tens of microseconds on a virtual machine, for every one of them; that
//! cost ate all of the second core's gain with tract's rayon pool here (README, "runtime
//! targets"). onnxruntime's answer is to spin, and so is this: after a job a worker spins
//! for [`SPIN`] waiting for the next, then parks on a condition variable. 5 ms covers the
//! serial stretches inside a step (a shorter spin lost part of the second core's gain
//! here, README "runtime targets"); a controller stepping at 10–30 Hz has the second core
//! spinning for at most 5 ms after each step and idle for the rest of the period.

use std::cell::UnsafeCell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// How long an idle worker spins before it parks.
pub const SPIN: Duration = Duration::from_millis(5);

type Job = *const (dyn Fn(usize) + Sync);

struct Shared {
    /// Bumped once per job; a worker runs the job when it sees a new value.
    generation: AtomicU64,
    /// The current job, valid while its generation is being run (the caller waits).
    job: UnsafeCell<Option<Job>>,
    done: AtomicUsize,
    panicked: AtomicBool,
    sleepers: AtomicUsize,
    lock: Mutex<()>,
    wake: Condvar,
}

// SAFETY: `job` is written only by the caller holding `run`'s exclusive section (the
// `busy` mutex) before the generation bump (Release) and read by workers after they see
// that bump (Acquire); it points at a `Sync` closure the caller keeps alive until every
// worker has reported done.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

pub struct SpinPool {
    shared: Arc<Shared>,
    workers: usize,
    /// One job at a time: two models sharing the pool never interleave their jobs.
    busy: Mutex<()>,
}

impl std::fmt::Debug for SpinPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SpinPool({} threads)", self.threads())
    }
}

impl SpinPool {
    /// A pool of `threads` in all: the calling thread plus `threads - 1` workers.
    pub fn new(threads: usize) -> SpinPool {
        let shared = Arc::new(Shared {
            generation: AtomicU64::new(0),
            job: UnsafeCell::new(None),
            done: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            sleepers: AtomicUsize::new(0),
            lock: Mutex::new(()),
            wake: Condvar::new(),
        });
        let workers = threads.max(1) - 1;
        for w in 0..workers {
            let s = shared.clone();
            std::thread::Builder::new()
                .name(format!("monolift-pool-{}", w + 1))
                .spawn(move || worker(&s, w + 1))
                .expect("spawn a pool thread");
        }
        SpinPool {
            shared,
            workers,
            busy: Mutex::new(()),
        }
    }

    pub fn threads(&self) -> usize {
        self.workers + 1
    }

    /// Runs `f(0)` … `f(threads - 1)`, one per thread, `f(0)` on the caller; returns when
    /// all have. A panic in a worker's share is raised here.
    pub fn run(&self, f: &(dyn Fn(usize) + Sync)) {
        if self.workers == 0 {
            f(0);
            return;
        }
        let _one = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        let s = &*self.shared;
        // SAFETY: workers read `job` only after the bump below and are done with it before
        // this function returns (the wait on `done`), so the erased lifetime never shows.
        unsafe {
            let erased: Job = std::mem::transmute::<&(dyn Fn(usize) + Sync), &'static (dyn Fn(usize) + Sync)>(f);
            *s.job.get() = Some(erased);
        }
        s.done.store(0, Ordering::Relaxed);
        s.generation.fetch_add(1, Ordering::SeqCst);
        if s.sleepers.load(Ordering::SeqCst) > 0 {
            let _g = s.lock.lock().unwrap_or_else(|p| p.into_inner());
            s.wake.notify_all();
        }
        let mine = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(0)));
        while s.done.load(Ordering::Acquire) < self.workers {
            std::hint::spin_loop();
        }
        if let Err(p) = mine {
            std::panic::resume_unwind(p);
        }
        if s.panicked.swap(false, Ordering::Relaxed) {
            panic!("a monolift pool thread panicked");
        }
    }
}

fn worker(s: &Shared, index: usize) {
    let mut seen = 0u64;
    loop {
        let started = Instant::now();
        let mut spins = 0u32;
        loop {
            let g = s.generation.load(Ordering::Acquire);
            if g != seen {
                seen = g;
                break;
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(256) && started.elapsed() > SPIN {
                let mut guard = s.lock.lock().unwrap_or_else(|p| p.into_inner());
                s.sleepers.fetch_add(1, Ordering::SeqCst);
                while s.generation.load(Ordering::SeqCst) == seen {
                    guard = s.wake.wait(guard).unwrap_or_else(|p| p.into_inner());
                }
                s.sleepers.fetch_sub(1, Ordering::SeqCst);
                drop(guard);
                seen = s.generation.load(Ordering::Acquire);
                break;
            }
            std::hint::spin_loop();
        }
        // SAFETY: see `Shared`: the job of generation `seen` stays valid until we report done.
        let job = unsafe { (*s.job.get()).expect("a job with its generation") };
        let f = unsafe { &*job };
        if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(index))).is_err() {
            s.panicked.store(true, Ordering::Relaxed);
        }
        s.done.fetch_add(1, Ordering::Release);
    }
}

/// Share `t` of `threads` of the items `0..n`: contiguous, as even as whole items allow.
pub fn share(n: usize, t: usize, threads: usize) -> std::ops::Range<usize> {
    (n * t / threads)..(n * (t + 1) / threads)
}

/// One pool per thread count for the whole process (workers live as long as it does).
pub fn shared_pool(threads: usize) -> Arc<SpinPool> {
    static POOLS: OnceLock<Mutex<HashMap<usize, Arc<SpinPool>>>> = OnceLock::new();
    let mut pools = POOLS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    pools
        .entry(threads.max(1))
        .or_insert_with(|| Arc::new(SpinPool::new(threads)))
        .clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_share_runs_once_per_job_across_many_jobs_and_a_park() {
        let pool = SpinPool::new(3);
        let hits: Vec<AtomicUsize> = (0..3).map(|_| AtomicUsize::new(0)).collect();
        for round in 0..2000 {
            if round == 1000 {
                // Long enough for the workers to park; the next job must wake them.
                std::thread::sleep(SPIN * 5);
            }
            pool.run(&|i| {
                hits[i].fetch_add(1, Ordering::Relaxed);
            });
        }
        for h in &hits {
            assert_eq!(h.load(Ordering::Relaxed), 2000);
        }
    }

    #[test]
    fn a_worker_panic_reaches_the_caller_and_the_pool_still_works() {
        let pool = SpinPool::new(2);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            pool.run(&|i| {
                if i == 1 {
                    panic!("boom");
                }
            })
        }));
        assert!(r.is_err());
        let n = AtomicUsize::new(0);
        pool.run(&|_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn one_thread_runs_inline() {
        let pool = SpinPool::new(1);
        let n = AtomicUsize::new(0);
        pool.run(&|i| {
            assert_eq!(i, 0);
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 1);
    }
}
