#![no_main]
//! See drr_fuzz::harness::read("nifti", ..).

use std::path::PathBuf;
use std::sync::LazyLock;

use libfuzzer_sys::fuzz_target;

static DIR: LazyLock<PathBuf> = LazyLock::new(|| drr_fuzz::scratch("nifti"));

fuzz_target!(|data: &[u8]| drr_fuzz::harness::run("nifti", &DIR, data));
