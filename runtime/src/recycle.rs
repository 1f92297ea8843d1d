//! A recycling global allocator for `monolift-run`: freed blocks are kept on per-size free
//! lists and handed out again, so once the control loop has run one step the same
//! allocations of every later step are served from blocks the process already holds and
//! never reach the system allocator (no `malloc` locks, no `mmap`/page faults on the
//! control path).
//!
//! tract allocates every node's output tensor on each run (tract 0.23 has no arena for
//! its CPU plan), and so do our own ops; this makes those allocations free-list pops.
//! Requests up to [`MAX_SMALL`] bytes (16-byte alignment) are rounded up to quarter powers
//! of two (at most 25% slack); larger ones, up to [`MAX_CACHED`], are kept by exact size and
//! alignment (a step has a few dozen distinct large tensors); anything else goes straight
//! to the system. Recycling starts with [`start`], which monolift-run calls once the policy
//! is loaded: loading makes large one-off allocations (the ONNX weights, copied through
//! tract's model stages) that should go back to the system. From then on cached blocks are
//! never returned: the process keeps the peak of each size it has had live at once during
//! the loop, which a control loop reaches in its first step. [`system_allocations`] counts
//! what reached the system (the alloc test checks that a step after warm-up adds none).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Largest request served from the size classes; larger ones are cached by exact size.
pub const MAX_SMALL: usize = 256 << 10;
/// Largest request cached at all.
pub const MAX_CACHED: usize = 256 << 20;
const ALIGN: usize = 16;
const MIN: usize = 16;
/// 16 bytes, then four classes per power of two up to `MAX_SMALL`.
const CLASSES: usize = 1 + 4 * (18 - 4);
/// Distinct exact sizes of large blocks kept (a step has a few dozen large tensors).
const LARGE_SLOTS: usize = 256;

/// Size class of a request of `size` bytes (≤ MAX_SMALL): its index and block size.
fn class(size: usize) -> (usize, usize) {
    if size <= MIN {
        return (0, MIN);
    }
    // size in (2^e, 2^(e+1)]: classes 2^e · 1.25, 1.5, 1.75, 2.
    let e = (usize::BITS - 1 - (size - 1).leading_zeros()) as usize;
    let quarter = 1usize << (e - 2);
    let q = (size - (1 << e)).div_ceil(quarter);
    ((e - 4) * 4 + q, (1 << e) + q * quarter)
}

/// A spin-locked value: the allocator cannot take a std mutex (it might allocate).
///
/// Under a real-time scheduler (SCHED_FIFO) a spin lock can invert priorities: a
/// low-priority thread preempted while holding it leaves a high-priority thread spinning on
/// the same core for as long as the holder is not scheduled. The critical sections here
/// are a free-list push or pop (a few instructions, no system call), and in `monolift-run`
/// the threads that allocate are the control loop, the camera reader and the kernels'
/// pool, which normally share one priority; give them different real-time priorities on one
/// core and this lock can stall the higher one. Against glibc and mimalloc (README, "Ours,
/// glibc's or mimalloc?"): the same step time here; mimalloc faults ≈ 25 pages back in per
/// step and has no shared lock (`--features mimalloc`).
struct Locked<T> {
    lock: AtomicBool,
    value: UnsafeCell<T>,
}

// SAFETY: `value` is only touched while `lock` is held, so sharing a `Locked<T>` hands the
// `T` from thread to thread: that needs `T: Send`.
unsafe impl<T: Send> Sync for Locked<T> {}

impl<T> Locked<T> {
    const fn new(value: T) -> Locked<T> {
        Locked {
            lock: AtomicBool::new(false),
            value: UnsafeCell::new(value),
        }
    }

    fn with<R>(&self, f: impl FnOnce(&mut T) -> R) -> R {
        while self
            .lock
            .compare_exchange_weak(false, true, Ordering::Acquire, Ordering::Relaxed)
            .is_err()
        {
            std::hint::spin_loop();
        }
        // SAFETY: the lock is held.
        let r = f(unsafe { &mut *self.value.get() });
        self.lock.store(false, Ordering::Release);
        r
    }
}

/// Heads of the free lists: a freed block's first word links to the next one.
struct Head(*mut u8);
// SAFETY: a head is only reached through its `Locked`.
unsafe impl Send for Head {}

static SMALL: [Locked<Head>; CLASSES] = [const { Locked::new(Head(std::ptr::null_mut())) }; CLASSES];
/// (size, align, head) per exact large size seen; size 0 = unused slot.
static LARGE: Locked<[(usize, usize, Head); LARGE_SLOTS]> =
    Locked::new([const { (0, 0, Head(std::ptr::null_mut())) }; LARGE_SLOTS]);
static SYSTEM: AtomicU64 = AtomicU64::new(0);
static RECYCLING: AtomicBool = AtomicBool::new(false);

/// From now on freed blocks are kept for reuse (call it when the loop is about to start).
pub fn start() {
    RECYCLING.store(true, Ordering::Release);
}

/// Requests that reached the system allocator so far (fresh blocks and pass-throughs).
pub fn system_allocations() -> u64 {
    SYSTEM.load(Ordering::Relaxed)
}

pub struct Recycling;

fn small(layout: &Layout) -> bool {
    layout.align() <= ALIGN && layout.size() <= MAX_SMALL
}

fn large(layout: &Layout) -> bool {
    !small(layout) && layout.size() <= MAX_CACHED && layout.align() <= 4096
}

fn pop(head: &mut Head) -> *mut u8 {
    let p = head.0;
    if !p.is_null() {
        // SAFETY: p is a free block whose first word is the link.
        head.0 = unsafe { *(p as *mut *mut u8) };
    }
    p
}

fn push(head: &mut Head, p: *mut u8) {
    // SAFETY: p is a block being freed, at least a pointer wide and aligned.
    unsafe { *(p as *mut *mut u8) = head.0 };
    head.0 = p;
}

unsafe impl GlobalAlloc for Recycling {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = if small(&layout) {
            let (i, size) = class(layout.size());
            let p = SMALL[i].with(pop);
            if !p.is_null() {
                return p;
            }
            // Always a whole class block, whenever it is made: any of them may later go
            // onto its list.
            Layout::from_size_align_unchecked(size, ALIGN)
        } else if large(&layout) {
            let (size, align) = (layout.size(), layout.align());
            let p = LARGE.with(|slots| {
                slots
                    .iter_mut()
                    .find(|s| s.0 == size && s.1 == align)
                    .map_or(std::ptr::null_mut(), |s| pop(&mut s.2))
            });
            if !p.is_null() {
                return p;
            }
            layout
        } else {
            layout
        };
        SYSTEM.fetch_add(1, Ordering::Relaxed);
        System.alloc(p)
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // Fresh blocks come zeroed from the system (calloc: untouched pages of a large one
        // stay unmapped, which the default alloc-then-memset would fault in); a recycled
        // one is cleared here.
        let cached = if small(&layout) {
            SMALL[class(layout.size()).0].with(pop)
        } else if large(&layout) {
            let (size, align) = (layout.size(), layout.align());
            LARGE.with(|slots| {
                slots
                    .iter_mut()
                    .find(|s| s.0 == size && s.1 == align)
                    .map_or(std::ptr::null_mut(), |s| pop(&mut s.2))
            })
        } else {
            std::ptr::null_mut()
        };
        if !cached.is_null() {
            cached.write_bytes(0, layout.size());
            return cached;
        }
        SYSTEM.fetch_add(1, Ordering::Relaxed);
        if small(&layout) {
            System.alloc_zeroed(Layout::from_size_align_unchecked(class(layout.size()).1, ALIGN))
        } else {
            System.alloc_zeroed(layout)
        }
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        let recycling = RECYCLING.load(Ordering::Acquire);
        if small(&layout) {
            let (i, size) = class(layout.size());
            if recycling {
                return SMALL[i].with(|h| push(h, p));
            }
            return System.dealloc(p, Layout::from_size_align_unchecked(size, ALIGN));
        }
        if large(&layout) && recycling {
            let (size, align) = (layout.size(), layout.align());
            let kept = LARGE.with(|slots| {
                let slot = match slots.iter().position(|s| s.0 == size && s.1 == align) {
                    Some(i) => Some(i),
                    None => slots.iter().position(|s| s.0 == 0),
                };
                slot.map(|i| {
                    let s = &mut slots[i];
                    (s.0, s.1) = (size, align);
                    push(&mut s.2, p);
                })
            });
            if kept.is_some() {
                return;
            }
        }
        System.dealloc(p, layout)
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // A small block already big enough (same class) is kept as it is.
        if small(&layout) && new_size <= MAX_SMALL && class(layout.size()).0 == class(new_size).0 {
            return p;
        }
        // SAFETY: the caller guarantees new_size is valid for layout's alignment.
        let new_layout = Layout::from_size_align_unchecked(new_size, layout.align());
        if !small(&layout) && !small(&new_layout) {
            // Both exact-size system blocks: let the system grow it in place (glibc remaps
            // large blocks without holding old and new at once; loading reads whole files so).
            SYSTEM.fetch_add(1, Ordering::Relaxed);
            return System.realloc(p, layout, new_size);
        }
        let q = self.alloc(new_layout);
        if !q.is_null() {
            std::ptr::copy_nonoverlapping(p, q, layout.size().min(new_size));
            self.dealloc(p, layout);
        }
        q
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_cover_every_size_with_at_most_a_quarter_of_slack() {
        let mut last = (0, MIN);
        for size in 1..=MAX_SMALL {
            let (i, block) = class(size);
            assert!(block >= size && i < CLASSES, "{size}: class {i} of {block} bytes");
            assert!(size <= MIN || (block - size) * 4 < block, "{size}: {block} bytes");
            assert!(
                i >= last.0 && (i > last.0 || block == last.1),
                "classes must rise with the size"
            );
            last = (i, block);
        }
        assert_eq!(class(MAX_SMALL), (CLASSES - 1, MAX_SMALL));
        assert_eq!(class(17), (1, 20));
        assert_eq!(class(32), (4, 32));
    }

    #[test]
    fn a_freed_block_is_handed_out_again_without_the_system() {
        let a = Recycling;
        start();
        unsafe {
            let l = Layout::from_size_align(3000, 8).unwrap();
            let p = a.alloc(l);
            p.write_bytes(7, 3000);
            a.dealloc(p, l);
            let before = system_allocations();
            // Same class (3000 and 2900 both round to 3072): the same block comes back.
            let q = a.alloc(Layout::from_size_align(2900, 16).unwrap());
            assert_eq!(q, p);
            assert_eq!(system_allocations(), before);
            assert_eq!(q as usize % ALIGN, 0);
            // A large block comes back by its exact size and alignment.
            let big = Layout::from_size_align(1 << 20, 64).unwrap();
            let l1 = a.alloc(big);
            a.dealloc(l1, big);
            let n = system_allocations();
            assert_eq!(a.alloc(big), l1);
            assert_eq!(system_allocations(), n);
            a.dealloc(l1, big);
            // Growing within the class keeps the block; past it, the contents move.
            let r = a.realloc(q, Layout::from_size_align(2900, 16).unwrap(), 3072);
            assert_eq!(r, q);
            let s = a.realloc(r, Layout::from_size_align(3072, 16).unwrap(), 10_000);
            assert_eq!(*s.add(2999), 7);
            a.dealloc(s, Layout::from_size_align(10_000, 16).unwrap());
            // Zeroed requests get zeroes, recycled block or not.
            let z = Layout::from_size_align(3000, 8).unwrap();
            let d = a.alloc(z);
            d.write_bytes(9, 3000);
            a.dealloc(d, z);
            let e = a.alloc_zeroed(z);
            assert_eq!(e, d);
            assert!((0..3000).all(|i| *e.add(i) == 0));
            a.dealloc(e, z);
            // A stricter alignment than the classes' goes by exact size and keeps it.
            let big = Layout::from_size_align(256, 4096).unwrap();
            let b = a.alloc(big);
            assert_eq!(b as usize % 4096, 0);
            a.dealloc(b, big);
        }
    }
}
