#![no_main]
//! See drr_fuzz::harness::read("nrrd", ..).

use std::path::PathBuf;
use std::sync::LazyLock;

use libfuzzer_sys::fuzz_target;

static DIR: LazyLock<PathBuf> = LazyLock::new(|| drr_fuzz::scratch("nrrd"));

fuzz_target!(|data: &[u8]| drr_fuzz::harness::run("nrrd", &DIR, data));
