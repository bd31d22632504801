//! Section 4 on a real CT (`--ct PATH`): the whole process as a user runs it, from the file to
//! the images on disk, `drr render` against `plastimatch drr` on the same file and geometry.
//! Time per frame (section 4's phantom rows) leaves out reading, converting, kernel builds and
//! writing; a user waits for all of them, and a real CT has far less air to skip.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use drr::render::DrrError;
use serde::Serialize;

use super::options::BenchOptions;

/// One ray model's whole processes.
#[derive(Clone, Debug, Serialize)]
pub struct PeerCtRow {
    pub ct: String,
    pub ours: String,
    pub theirs: String,
    pub views: usize,
    pub detector: [usize; 2],
    /// Wall and CPU (user + system) seconds of each process, start to exit.
    pub our_wall_s: f64,
    pub our_cpu_s: f64,
    pub their_wall_s: f64,
    pub their_cpu_s: f64,
    /// Their wall time over ours: above 1, drr is faster.
    pub speedup: f64,
    /// The 1-minute load average before and after (other work on the machine slows both).
    pub load_before: f64,
    pub load_after: f64,
}

/// CPU seconds of this process's waited-for children so far (Linux: /proc/self/stat cutime and
/// cstime, in clock ticks of 1/100 s).
fn children_cpu_s() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name (which may hold spaces) start at its closing parenthesis.
    let after = s.rsplit_once(')').map_or("", |x| x.1);
    let f: Vec<&str> = after.split_whitespace().collect();
    // cutime and cstime are fields 16 and 17 of stat; `after` starts at field 3.
    let tick = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (tick(13) + tick(14)) / 100.0
}

fn load_average() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(f64::NAN)
}

/// Runs `cmd` to its end; its wall and CPU seconds.
fn timed(mut cmd: Command) -> Result<(f64, f64), String> {
    let cpu = children_cpu_s();
    let t = Instant::now();
    let o = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .map_err(|e| format!("cannot start {:?}: {e}", cmd.get_program()))?;
    let wall = t.elapsed().as_secs_f64();
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        return Err(format!(
            "{:?} exited with {}: {}",
            cmd.get_program(),
            o.status,
            err.trim().lines().last().unwrap_or("")
        ));
    }
    Ok((wall, children_cpu_s() - cpu))
}

/// The CT's centre as plastimatch places it: plastimatch 1.9.4 ignores direction cosines, so
/// its voxel (i, j, k) lies at origin + spacing x index.
fn plastimatch_centre_mm(ct: &Path) -> Result<[f64; 3], DrrError> {
    let part = drr::io::read_volume_region(ct, &drr::io::Quiet, &drr::io::Region::EMPTY)?;
    let v = part.volume;
    Ok([0, 1, 2].map(|a| v.origin_mm[a] + v.spacing_mm[a] * (v.dims[a] as f64 - 1.0) / 2.0))
}

/// Runs both programs on `ct` for exact and trilinear at step 1 (plastimatch's `uniform`).
pub fn peer_ct(
    ct: &Path,
    dir: &Path,
    opts: &BenchOptions,
    out: &mut dyn FnMut(&str),
) -> Result<Vec<PeerCtRow>, DrrError> {
    let [rows, cols] = opts.detector;
    let views = if opts.quick { 4 } else { 20 };
    let centre = plastimatch_centre_mm(ct)?;
    let exe = std::env::current_exe().map_err(|source| DrrError::Io {
        path: "drr".into(),
        source,
    })?;
    out(&format!(
        "   {}: the whole process (read, convert, build, render, write) for {views} views of {rows}x{cols}",
        ct.display()
    ));
    let mut rows_out = Vec::new();
    for (ours, flags, theirs) in [
        ("exact", &["--algorithm", "exact"][..], "exact"),
        (
            "trilinear 1 voxel",
            &["--algorithm", "trilinear", "--step", "1"][..],
            "uniform",
        ),
    ] {
        let load_before = load_average();
        let mut drr = Command::new(&exe);
        drr.args(["render", "-I"])
            .arg(ct)
            .args(flags)
            .args(["--num-angles", &views.to_string()])
            .args(["--dim", &format!("{rows} {cols}")])
            .arg("-o")
            .arg(dir.join(format!("ct_{theirs}.pfm")));
        let mut pl = Command::new("plastimatch");
        pl.args(["drr", "-A", "cpu", "-i", theirs, "-t", "pfm"])
            .args(["--sad", "1000", "--sid", "1500", "-z", "600 600"])
            .args(["-r", &format!("{cols} {rows}")])
            .args(["-o", &format!("{} {} {}", centre[0], centre[1], centre[2])])
            .args([
                "-a",
                &views.to_string(),
                "-N",
                &format!("{}", 360.0 / views as f64),
            ])
            .arg("-O")
            .arg(dir.join(format!("pl_{theirs}_")))
            .arg(ct);
        let run = timed(drr).and_then(|a| timed(pl).map(|b| (a, b)));
        let ((our_wall_s, our_cpu_s), (their_wall_s, their_cpu_s)) = match run {
            Ok(v) => v,
            Err(e) => {
                out(&format!("   {ours}: {e}"));
                continue;
            }
        };
        let row = PeerCtRow {
            ct: ct.display().to_string(),
            ours: ours.into(),
            theirs: format!("-i {theirs}"),
            views,
            detector: opts.detector,
            our_wall_s,
            our_cpu_s,
            their_wall_s,
            their_cpu_s,
            speedup: their_wall_s / our_wall_s,
            load_before,
            load_after: load_average(),
        };
        out(&format!(
            "   drr {:<18} {:>7.2} s ({:>6.2} s CPU)   plastimatch {:<11} {:>7.2} s ({:>6.2} s CPU)   ratio {:>5.2}x   load {:.1} -> {:.1}",
            row.ours,
            row.our_wall_s,
            row.our_cpu_s,
            row.theirs,
            row.their_wall_s,
            row.their_cpu_s,
            row.speedup,
            row.load_before,
            row.load_after
        ));
        rows_out.push(row);
    }
    Ok(rows_out)
}
