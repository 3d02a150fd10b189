//! A counting global allocator for the tests that prove a real-time path allocates
//! nothing: install it in a test binary with
//! `#[global_allocator] static GLOBAL: CountingAllocator = CountingAllocator;` and compare
//! [`allocations`] before and after the code under test. It counts every allocation and
//! reallocation of the process (all threads), so such a test binary holds one test.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

/// The system allocator, counting.
pub struct CountingAllocator;

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations and reallocations so far (meaningful with [`CountingAllocator`] installed).
pub fn allocations() -> usize {
    ALLOCATIONS.load(Ordering::SeqCst)
}
