//! Counting allocations made on the control thread: the nodes' binaries install
//! [`CountingAllocator`] as their global allocator, the harness marks its control thread, and
//! every node's SUMMARY says how many of its ticks allocated (the loop's rule is none; the
//! rare events it logs, such as a mode change, are the only allowed exceptions). Other threads
//! pay one thread-local read per allocation.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

/// The system allocator, counting the calls made on a marked thread.
pub struct CountingAllocator;

#[inline]
fn note() {
    // `try_with`: no panic while a thread is being torn down (these cells have no destructor).
    let _ = COUNTING.try_with(|on| {
        if on.get() {
            let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        }
    });
}

// SAFETY: every call is forwarded unchanged to `System`; the counting touches only
// thread-local cells that never allocate.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: the caller's contract for `alloc` is passed on as is.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Starts counting the calling thread's allocations.
pub fn count_this_thread() {
    COUNTING.with(|on| on.set(true));
}

/// Allocations counted on the calling thread so far (0 when it is not counted, or when the
/// process's global allocator is not [`CountingAllocator`]).
#[inline]
pub fn this_thread_allocations() -> u64 {
    COUNT.try_with(Cell::get).unwrap_or(0)
}

/// Whether the process's global allocator counts: an allocation made on a counted thread
/// shows in [`this_thread_allocations`].
pub fn counting_installed() -> bool {
    let was = COUNTING.with(Cell::get);
    count_this_thread();
    let before = this_thread_allocations();
    drop(std::hint::black_box(Box::new(0u8)));
    let installed = this_thread_allocations() > before;
    COUNTING.with(|on| on.set(was));
    installed
}
