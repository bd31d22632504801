//! The largest single allocation each test thread makes (a global allocator that records it),
//! so a test can show that a header's claim was refused before memory was sized by it
//! (tests/it/bad_input.rs, tests/fuzz_inputs.rs). It is the allocator of every test in the
//! binary that holds it; the record is per thread, so tests running beside each other do not
//! see each other's allocations.

use std::cell::Cell;

struct Peak;

thread_local! {
    static PEAK_BYTES: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    // try_with: the slot may be gone while a thread exits.
    let _ = PEAK_BYTES.try_with(|p| p.set(p.get().max(size)));
}

// SAFETY: forwards to the system allocator unchanged; the bookkeeping never allocates.
unsafe impl std::alloc::GlobalAlloc for Peak {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        note(layout.size());
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        note(layout.size());
        unsafe { std::alloc::System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static PEAK: Peak = Peak;

/// Runs `f` and returns its result with the largest single allocation it made on this thread.
pub fn peak_of<T>(f: impl FnOnce() -> T) -> (T, usize) {
    PEAK_BYTES.with(|p| p.set(0));
    let out = f();
    (out, PEAK_BYTES.with(Cell::get))
}
