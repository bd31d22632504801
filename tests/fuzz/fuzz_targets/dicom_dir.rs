#![no_main]
//! See drr_fuzz::harness::read("dicom_dir", ..).

use std::path::PathBuf;
use std::sync::LazyLock;

use libfuzzer_sys::fuzz_target;

static DIR: LazyLock<PathBuf> = LazyLock::new(|| drr_fuzz::scratch("dicom_dir"));

fuzz_target!(|data: &[u8]| drr_fuzz::harness::run("dicom_dir", &DIR, data));
