//! A counting global allocator for the tests that prove a real-time path allocates
//! nothing: install it in a test binary with
//! `#[global_allocator] static GLOBAL: CountingAllocator = CountingAllocator;` and compare
//! [`allocations`] before and after the code under test, run on the test's own thread.
//!
//! It counts the allocations and reallocations of the calling thread only: the test
//! harness's own threads allocate when they please (printing, timing the test), and on a
//! loaded machine they did so inside a measured window (4 allocations that were not the
//! code's). The real-time loops' bodies run on the test's thread in these tests.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    // Const-initialised and without a destructor: reading it never allocates.
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn count() {
    // `try_with`: a thread being torn down may still free and allocate.
    let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
}

/// The system allocator, counting per thread.
pub struct CountingAllocator;

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations and reallocations of the calling thread so far (meaningful with
/// [`CountingAllocator`] installed).
pub fn allocations() -> usize {
    ALLOCATIONS.try_with(Cell::get).unwrap_or(0)
}
