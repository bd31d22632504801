//! Support for the fuzz targets: the shared harness, a scratch directory per target (readers
//! take paths, so each input is written to a file first), and an allocation guard.

pub mod harness;

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::path::PathBuf;

/// The largest single allocation an input may cause. Inputs are a few KiB, so an allocation
/// near this size was sized by what a header claims rather than by data actually present:
/// the bug this guard exists to find (a header claiming 10^12 voxels must be refused before
/// anything is allocated for them). libFuzzer's own -malloc_limit_mb needs a sanitizer's
/// allocator hooks; this works with `--sanitizer none` too.
pub const MAX_ALLOC_BYTES: usize = 256 << 20;

struct Guard;

fn guard(size: usize) {
    if size > MAX_ALLOC_BYTES {
        // No formatting here: it could allocate.
        let _ = std::io::stderr()
            .write_all(b"\n==drr-fuzz== allocation of more than 256 MiB requested\n");
        std::process::abort();
    }
}

// SAFETY: forwards to the system allocator unchanged, after a size check that never allocates.
unsafe impl GlobalAlloc for Guard {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        guard(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        guard(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        guard(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GUARD: Guard = Guard;

/// A scratch directory for target `name`, unique to this process (in /dev/shm when there is
/// one, so writing each input costs no disk I/O). Left behind at exit; it holds a few KiB.
pub fn scratch(name: &str) -> PathBuf {
    let base = if std::path::Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    };
    let dir = base.join(format!("drr-fuzz-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("create the scratch directory");
    dir
}
