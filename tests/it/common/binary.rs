//! Running the `drr` binary, and reading the files it writes. Also a module of tests/mpi.rs
//! (`#[path]`), so it uses std only.

use std::path::Path;
use std::process::{Command, Output};

/// `drr ARGS` in `dir`, to run or to give an environment first.
pub fn drr_command(dir: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_drr"));
    c.current_dir(dir).args(args);
    c
}

/// Runs `drr ARGS` in `dir`.
pub fn drr(dir: &Path, args: &[&str]) -> Output {
    drr_command(dir, args).output().expect("run drr")
}

/// Fails with what drr printed to stderr unless it exited with success.
#[track_caller]
pub fn assert_success(out: &Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Little-endian float32 values.
pub fn f32s_le(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// The float32 data of an NPY file drr wrote, after its header.
pub fn read_npy(path: &Path) -> Vec<f32> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let header_len = u16::from_le_bytes([b[8], b[9]]) as usize;
    f32s_le(&b[10 + header_len..])
}

/// The names of the files in `dir`, sorted.
pub fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}
