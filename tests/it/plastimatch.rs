//! `drr --algorithm exact` against `plastimatch drr -i exact` on the same volume and geometry,
//! when plastimatch is installed (.ci/run installs Debian's package; otherwise the test says it
//! is skipped).
//!
//! plastimatch 1.9.4 differs from its own help text in ways the comparison must undo (checked
//! against the binary, see README: plastimatch): `-r`, `-z` and `-c` take columns first;
//! `-y` is in radians; pixels hold sum(length x mu) / 10; PFM rows are written top first; and
//! the exact tracer drops the last voxel of every ray, so the volume gets a zero border.

use crate::common::binary::f32s_le;
use crate::common::*;

use std::process::Command;
use std::sync::Arc;

use drr::geometry::ConeBeam;

fn plastimatch_available() -> bool {
    Command::new("plastimatch")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

fn read_pfm_top_first(path: &std::path::Path) -> (usize, usize, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let mut lines = 0;
    let mut header_end = 0;
    for (i, b) in bytes.iter().enumerate() {
        if *b == b'\n' {
            lines += 1;
            if lines == 3 {
                header_end = i + 1;
                break;
            }
        }
    }
    let header = std::str::from_utf8(&bytes[..header_end]).unwrap();
    let dims: Vec<usize> = header
        .lines()
        .nth(1)
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    let (cols, rows) = (dims[0], dims[1]);
    let data = f32s_le(&bytes[header_end..header_end + 4 * rows * cols]);
    (rows, cols, data)
}

#[test]
fn exact_mode_matches_plastimatch_exact() {
    if !plastimatch_available() {
        eprintln!("skipped: plastimatch is not installed (Debian: apt-get install plastimatch)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // Attenuation in 1/mm with structure in every direction, inside a border of zeros. Spacing
    // and origin are exact in f32 (plastimatch parses them as floats).
    let dims = [34, 28, 22];
    let vol = volume(
        dims,
        [1.25, 0.75, 2.0],
        [-20.625, -10.125, -21.0],
        |x, y, z| {
            if x == 0
                || y == 0
                || z == 0
                || x == dims[0] - 1
                || y == dims[1] - 1
                || z == dims[2] - 1
            {
                0.0
            } else {
                0.01 + 0.002 * ((x * 7 + y * 5 + z * 3) % 11) as f32
            }
        },
    );
    let mha = dir.path().join("vol.mha");
    drr::io::metaimage::write(&mha, &vol, false).unwrap();
    let exec = sim(1);
    let g = march_graph("Exact", 1.0, 3, "Buffer");
    let (rows, cols) = (37usize, 45usize);
    for (i, &angle_rad) in [0.0f32, 0.5, 2.0, -1.25].iter().enumerate() {
        let prefix = dir.path().join(format!("p{i}_"));
        let out = Command::new("plastimatch")
            .args([
                "drr", "-A", "cpu", "-i", "exact", "-P", "none", "-t", "pfm", "--sad", "700",
                "--sid", "1100",
            ])
            .args([
                "-r",
                &format!("{cols} {rows}"),
                "-z",
                "90 74",
                "-c",
                "22.5 17.25",
                "-o",
                "1.5 -2 3",
            ])
            .args([
                "-y",
                &angle_rad.to_string(),
                "-O",
                prefix.to_str().unwrap(),
                mha.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "plastimatch failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let (r, c, theirs) = read_pfm_top_first(&dir.path().join(format!("p{i}_0000.pfm")));
        assert_eq!((r, c), (rows, cols));
        let view = ConeBeam {
            sad_mm: 700.0,
            sid_mm: 1100.0,
            dim: [rows, cols],
            detector_size_mm: [74.0, 90.0],
            image_center_px: Some([17.25, 22.5]),
            isocenter_mm: [1.5, -2.0, 3.0],
            gantry_angle_deg: (angle_rad as f64).to_degrees(),
            ..ConeBeam::default()
        };
        let ours = render(&exec, &g, &Arc::clone(&vol), &view.projection());
        let max = ours.max();
        assert!(max > 0.1, "the view must see the volume");
        let mut worst = 0f32;
        for (k, (&a, &b)) in ours.data.iter().zip(&theirs).enumerate() {
            let d = (a - 10.0 * b).abs();
            worst = worst.max(d);
            // plastimatch traces in double; we trace in f32 (see tests/it/exact.rs). 1e-5 of the
            // image's range, as the exact-mode box tests.
            assert!(
                d <= 1e-5 * max,
                "angle {angle_rad} rad, pixel ({}, {}): drr {a}, plastimatch x10 {}",
                k / cols,
                k % cols,
                10.0 * b
            );
        }
        eprintln!(
            "angle {angle_rad} rad: max |drr - plastimatch| = {worst:.2e} (image max {max:.3})"
        );
    }
}
