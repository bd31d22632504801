#![no_main]
//! See drr_fuzz::harness::graph.

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| drr_fuzz::harness::graph(data));
