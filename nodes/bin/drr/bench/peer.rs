//! Section 4, the peer: `plastimatch drr` on the same volume and geometry, in the same run, its
//! time per frame and images against ours.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Instant;

use drr::brick::Model;
use drr::engine::{Backend, DeviceInfo, DeviceKind, Executor};
use drr::phantom;
use drr::render::{DrrError, Renderer, Setup};
use drr::vocab::Storage;

use super::options::{BenchOptions, MU_WATER};
use super::pipeline::Pipeline;
use super::report::{BenchReport, PeerRow, Stats, label};
use super::throughput::sweep;

fn plastimatch_version() -> Option<String> {
    let o = Command::new("plastimatch").arg("--version").output().ok()?;
    o.status
        .success()
        .then(|| String::from_utf8_lossy(&o.stdout).trim().to_string())
}

/// Runs `plastimatch drr` over the sweep; returns the median time per frame after the first
/// (from the arrival of its per-frame lines, line-buffered) and its images (x10: it writes
/// sum(length x mu) / 10).
fn run_plastimatch(
    volume_path: &Path,
    dir: &Path,
    algorithm: &str,
    detector: [usize; 2],
    angles: usize,
) -> Result<(f64, Vec<Vec<f32>>), String> {
    let prefix = dir.join(format!("{algorithm}_"));
    let [rows, cols] = detector;
    let mut cmd = Command::new("stdbuf");
    cmd.args([
        "-oL",
        "plastimatch",
        "drr",
        "-A",
        "cpu",
        "-i",
        algorithm,
        "-P",
        "none",
        "-t",
        "pfm",
    ])
    .args([
        "--sad",
        "1000",
        "--sid",
        "1500",
        "-r",
        &format!("{cols} {rows}"),
        "-z",
        "600 600",
    ])
    .args([
        "-c",
        &format!(
            "{} {}",
            (cols as f64 - 1.0) / 2.0,
            (rows as f64 - 1.0) / 2.0
        ),
    ])
    .args([
        "-y",
        "0",
        "-a",
        &angles.to_string(),
        "-N",
        &format!("{}", 360.0 / angles as f64),
    ])
    .args([
        "-O",
        &prefix.display().to_string(),
        &volume_path.display().to_string(),
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("cannot start plastimatch through stdbuf: {e}"))?;
    let stdout = child.stdout.take().ok_or("no stdout")?;
    let mut marks = Vec::new();
    for line in BufReader::new(stdout).lines() {
        let line = line.map_err(|e| e.to_string())?;
        if line.starts_with("Rendering DRR") || line.starts_with("Total time") {
            marks.push(Instant::now());
        }
    }
    let status = child.wait().map_err(|e| e.to_string())?;
    if !status.success() {
        return Err(format!("plastimatch exited with {status}"));
    }
    let frames: Vec<f64> = marks
        .windows(2)
        .skip(1)
        .map(|w| (w[1] - w[0]).as_secs_f64() * 1e3)
        .collect();
    let mut images = Vec::with_capacity(angles);
    for k in 0..angles {
        let path = dir.join(format!("{algorithm}_{k:04}.pfm"));
        let (r, c, data) = read_pfm(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        if (r, c) != (rows, cols) {
            return Err(format!(
                "{}: {r}x{c}, expected {rows}x{cols}",
                path.display()
            ));
        }
        images.push(data.into_iter().map(|v| 10.0 * v).collect());
    }
    Ok((Stats::of(&frames).median, images))
}

/// A PFM image as plastimatch writes it (little-endian, rows top first).
fn read_pfm(path: &Path) -> Result<(usize, usize, Vec<f32>), String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    let mut ends = bytes
        .iter()
        .enumerate()
        .filter(|(_, b)| **b == b'\n')
        .map(|(i, _)| i);
    let (_, l2, l3) = (ends.next(), ends.next(), ends.next());
    let (Some(l2), Some(l3)) = (l2, l3) else {
        return Err("not a PFM header".into());
    };
    let header = std::str::from_utf8(&bytes[..l3]).map_err(|e| e.to_string())?;
    let dims: Vec<usize> = header[..l2]
        .lines()
        .nth(1)
        .unwrap_or("")
        .split_whitespace()
        .filter_map(|v| v.parse().ok())
        .collect();
    let [cols, rows] = dims[..] else {
        return Err("PFM size line".into());
    };
    let data = &bytes[l3 + 1..];
    if data.len() < rows * cols * 4 {
        return Err(format!(
            "PFM holds {} bytes, {rows}x{cols} floats need {}",
            data.len(),
            rows * cols * 4
        ));
    }
    Ok((
        rows,
        cols,
        data.chunks_exact(4)
            .take(rows * cols)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    ))
}

/// Runs the section (skipped, saying why, when plastimatch is not installed).
pub fn peer<B: Backend>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    report: &mut BenchReport,
    out: &mut dyn FnMut(&str),
) -> Result<(), DrrError> {
    // A plastimatch-class CT: 512 x 512 x 133 voxels, 500 mm field of view.
    let dims = if opts.quick {
        [256, 256, 67]
    } else {
        [512, 512, 133]
    };
    let angles = if opts.quick {
        8
    } else {
        opts.angles.clamp(2, 36)
    };
    out(&format!(
        "\n4. Against plastimatch drr on this machine: {}x{}x{} body in 1/mm, {}x{} detector, {angles} views, time per frame after the first, in one process each",
        dims[0], dims[1], dims[2], opts.detector[0], opts.detector[1]
    ));
    let Some(version) = plastimatch_version() else {
        let why = "plastimatch is not installed (Debian: apt-get install plastimatch)".to_string();
        out(&format!("   skipped: {why}"));
        report.peer_skipped = Some(why);
        return Ok(());
    };
    out(&format!("   {version}"));
    let volume = Arc::new(phantom::body(dims).mu_from_hu(MU_WATER as f32));
    let dir = tempfile_dir()?;
    let path = dir.join("body.mha");
    drr::io::metaimage::write(&path, &volume, false)?;
    let views = sweep(opts.detector, angles);
    // The CPU devices: plastimatch runs on the CPU, so the comparison is CPU against CPU.
    let cpus: Vec<DeviceInfo> = devices
        .iter()
        .filter(|d| d.kind == DeviceKind::Cpu)
        .cloned()
        .collect();
    let set = if cpus.is_empty() {
        devices.to_vec()
    } else {
        cpus
    };
    for (ours, model, step, theirs) in [
        ("exact", Model::Exact, 1.0f32, "exact"),
        ("trilinear 1 voxel", Model::Trilinear, 1.0, "uniform"),
    ] {
        let (their_ms, their_images) =
            match run_plastimatch(&path, &dir, theirs, opts.detector, angles) {
                Ok(v) => v,
                Err(e) => {
                    out(&format!("   plastimatch -i {theirs} failed: {e}"));
                    report.peer_skipped = Some(e);
                    continue;
                }
            };
        // int16 voxels, as `drr render` stores them where only CPUs render.
        let g = Arc::new(Pipeline::march(model, step, Storage::I16, false).graph()?);
        let setup = Setup {
            max_detector: opts.detector,
            devices: Some(&set),
            ..Setup::default()
        };
        let mut r = Renderer::with(exec, g, volume.clone(), setup)?;
        r.render(&views[0])?;
        let mut times = Vec::new();
        let (mut worst_max, mut worst_rms) = (0f64, 0f64);
        for (p, theirs_img) in views.iter().zip(&their_images) {
            let t = Instant::now();
            let img = r.render(p)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            let peak = img.max().max(1e-30) as f64;
            let (mut m, mut sq) = (0f64, 0f64);
            for (&a, &b) in img.data.iter().zip(theirs_img) {
                let d = (a - b) as f64;
                m = m.max(d.abs());
                sq += d * d;
            }
            worst_max = worst_max.max(m / peak);
            worst_rms = worst_rms.max((sq / img.data.len() as f64).sqrt() / peak);
        }
        let our_ms = Stats::of(&times[1.min(times.len() - 1)..]).median;
        let row = PeerRow {
            ours: ours.into(),
            theirs: format!("-i {theirs}"),
            devices: label(&set),
            our_frame_ms: our_ms,
            their_frame_ms: their_ms,
            speedup: their_ms / our_ms,
            max_rel_diff: worst_max,
            rms_rel_diff: worst_rms,
        };
        out(&format!(
            "   drr {:<18} {:>8.1} ms/frame on {}   plastimatch {:<11} {:>8.1} ms/frame   ratio {:>5.2}x   images differ by {:.1e} max, {:.1e} RMS (of the peak)",
            row.ours,
            row.our_frame_ms,
            row.devices,
            row.theirs,
            row.their_frame_ms,
            row.speedup,
            row.max_rel_diff,
            row.rms_rel_diff
        ));
        report.peer.push(row);
    }
    if let Some(ct) = &opts.ct {
        report.peer_ct = super::peer_ct::peer_ct(ct, &dir, opts, out)?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn tempfile_dir() -> Result<std::path::PathBuf, DrrError> {
    let dir = std::env::temp_dir().join(format!("drr-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|source| DrrError::Io {
        path: dir.clone(),
        source,
    })?;
    Ok(dir)
}
