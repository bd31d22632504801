//! `drr render` as a new user meets it (issue 18): a CT far from the world origin is framed by
//! default, views that miss or cut the volume are warnings naming the cause (errors under
//! `--strict`), ignored flags are warned about, and the summary says what was done.

use std::path::Path;
use std::process::Output;

use crate::common::binary::{assert_success, drr, drr_command, files_in, read_npy};

/// 32x32 pixels over the default 600 mm detector (18.75 mm each, 12.5 mm at the isocentre).
const DETECTOR: [&str; 2] = ["--dim", "32 32"];

/// A CT-like volume in Hounsfield units, as a scanner puts it: its centre far from the world
/// origin, at (30, -20, -400) mm. 20^3 voxels of 10 mm; air (-1000 HU) around a 100 mm cube of
/// water (0 HU) in its middle.
fn write_ct(dir: &Path) -> &'static str {
    let n = 20;
    let data: Vec<f32> = (0..n * n * n)
        .map(|k| {
            let (i, j, l) = (k % n, (k / n) % n, k / (n * n));
            let inside = [i, j, l].iter().all(|&x| (5..15).contains(&x));
            if inside { 0.0 } else { -1000.0 }
        })
        .collect();
    let centre = [30.0, -20.0, -400.0];
    let v = drr::Volume::new(
        [n; 3],
        [10.0; 3],
        centre.map(|c| c - 95.0),
        drr::Volume::identity_direction(),
        drr::Units::Hounsfield,
        data,
    )
    .unwrap();
    drr::io::metaimage::write(&dir.join("ct.mha"), &v, false).unwrap();
    "ct.mha"
}

fn run(dir: &Path, extra: &[&str]) -> Output {
    let ct = write_ct(dir);
    let mut args = vec!["render", "-I", ct, "--devices", "cpu"];
    args.extend(DETECTOR);
    args.extend(extra);
    drr(dir, &args)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The image's centroid (row, col), weighted by value, and its total.
fn centroid(image: &[f32], cols: usize) -> ([f64; 2], f64) {
    let mut sum = [0.0; 2];
    let mut total = 0.0;
    for (k, &v) in image.iter().enumerate() {
        let (r, c) = ((k / cols) as f64, (k % cols) as f64);
        sum[0] += r * v as f64;
        sum[1] += c * v as f64;
        total += v as f64;
    }
    ([sum[0] / total, sum[1] / total], total)
}

#[test]
fn a_ct_far_from_the_origin_is_framed_by_default() {
    let dir = tempfile::tempdir().unwrap();
    for angle in ["0", "90"] {
        let out = run(dir.path(), &["--gantry-angle", angle, "-o", "d.npy"]);
        assert_success(&out);
        assert!(!stderr(&out).contains("warning"), "{}", stderr(&out));
        let image = read_npy(&dir.path().join("d.npy"));
        let ([r, c], total) = centroid(&image, 32);
        // The water cube's shadow is centred on the detector, and the edges see only air.
        assert!(total > 0.0);
        assert!((r - 15.5).abs() < 0.3 && (c - 15.5).abs() < 0.3, "{r} {c}");
        let edge = (0..32).flat_map(|k| [k, 32 * 31 + k, 32 * k, 32 * k + 31]);
        assert!(edge.map(|k| image[k]).all(|v| v == 0.0));
    }
    // plastimatch's default, the world origin, misses it: an empty image and a warning that
    // says why and what to do.
    let out = run(dir.path(), &["--isocenter", "0 0 0", "-o", "o.npy"]);
    assert_success(&out);
    let err = stderr(&out);
    assert!(
        err.contains("warning: the volume's shadow misses the 32x32 detector")
            && err.contains("--isocenter center puts it there")
            && err.contains("(30.0 -20.0 -400.0)"),
        "{err}"
    );
    assert!(
        read_npy(&dir.path().join("o.npy"))
            .iter()
            .all(|&v| v == 0.0)
    );
    // Under --strict it is an error: exit 2, nothing written.
    let out = run(
        dir.path(),
        &["--isocenter", "0 0 0", "--strict", "-o", "s.npy"],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("(--strict)"), "{}", stderr(&out));
    assert!(!dir.path().join("s.npy").exists());
    // An explicit `center` is the default's view.
    let out = run(
        dir.path(),
        &[
            "--isocenter",
            "center",
            "--gantry-angle",
            "90",
            "-o",
            "c.npy",
        ],
    );
    assert_success(&out);
    assert_eq!(
        read_npy(&dir.path().join("c.npy")),
        read_npy(&dir.path().join("d.npy"))
    );
}

#[test]
fn a_detector_before_the_volume_is_named_and_strict_refuses_it() {
    let dir = tempfile::tempdir().unwrap();
    // The detector 500 mm in front of the isocentre, between the source and the patient.
    let out = run(
        dir.path(),
        &["--sad", "1500", "--sid", "1000", "-o", "a.npy"],
    );
    assert_success(&out);
    let err = stderr(&out);
    assert!(
        err.contains("the detector is between the source and the volume")
            && err.contains("--sid 1000 is not beyond --sad 1500"),
        "{err}"
    );
    assert!(
        read_npy(&dir.path().join("a.npy"))
            .iter()
            .all(|&v| v == 0.0)
    );
    let out = run(
        dir.path(),
        &["--sad", "1500", "--sid", "1000", "--strict", "-o", "b.npy"],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(!dir.path().join("b.npy").exists());
    // A detector through the volume cuts it: a warning that names it.
    let out = run(
        dir.path(),
        &["--sad", "1000", "--sid", "1050", "-o", "c.npy"],
    );
    assert_success(&out);
    assert!(
        stderr(&out).contains("the detector cuts through the volume"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn a_volume_partly_on_the_detector_is_a_warning_even_under_strict() {
    let dir = tempfile::tempdir().unwrap();
    // The isocentre 210 mm above the volume's centre: most of the shadow falls below the
    // detector (which spans +-200 mm at the isocentre).
    let out = run(
        dir.path(),
        &["--isocenter", "30 -20 -190", "--strict", "-o", "p.npy"],
    );
    assert_success(&out);
    let err = stderr(&out);
    assert!(
        err.contains("of the volume's projected bounding box lands on the detector")
            && err.contains("--isocenter center"),
        "{err}"
    );
    let image = read_npy(&dir.path().join("p.npy"));
    // Rows grow downwards: the part that lands is at the bottom of the image.
    let ([r, _], total) = centroid(&image, 32);
    assert!(total > 0.0 && r > 24.0, "{r}");
}

#[test]
fn several_views_are_warned_about_together() {
    let dir = tempfile::tempdir().unwrap();
    // The isocentre 400 mm above the volume: every view misses it, for the same reason, told
    // once.
    let out = run(
        dir.path(),
        &[
            "--isocenter",
            "30 -20 0",
            "--num-angles",
            "4",
            "-o",
            "v.npy",
        ],
    );
    assert_success(&out);
    let err = stderr(&out);
    assert!(
        err.contains("warning: all 4 views: the volume's shadow misses"),
        "{err}"
    );
    assert_eq!(err.matches("warning:").count(), 1, "{err}");
}

#[test]
fn ignored_flags_are_warned_about_and_strict_refuses_them() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (
            &["--algorithm", "exact", "--step", "0.5"],
            "--step 0.5 is ignored: --algorithm exact",
        ),
        (
            &["--nrm", "1 0 0", "--num-angles", "3"],
            "--num-angles 3 is ignored: --nrm fixes the view",
        ),
        (
            &["--nrm", "1 0 0", "--gantry-angle", "30"],
            "--gantry-angle 30 is ignored",
        ),
        (
            &["--gantry-angle-spacing", "10"],
            "--gantry-angle-spacing is ignored: there is one view",
        ),
        (
            &["--autoscale", "--intensity-scale", "3"],
            "--intensity-scale 3 is ignored: --autoscale",
        ),
    ];
    for (flags, want) in cases {
        let mut args = flags.to_vec();
        args.extend(["-o", "w.npy"]);
        let out = run(dir.path(), &args);
        assert_success(&out);
        assert!(
            stderr(&out).contains(&format!("warning: {want}")),
            "{flags:?}: {}",
            stderr(&out)
        );
        std::fs::remove_file(dir.path().join("w.npy")).unwrap();
        args.push("--strict");
        let out = run(dir.path(), &args);
        assert_eq!(out.status.code(), Some(2), "{flags:?}");
        assert!(
            stderr(&out).contains(want) && stderr(&out).contains("(--strict)"),
            "{flags:?}: {}",
            stderr(&out)
        );
        assert!(!dir.path().join("w.npy").exists(), "{flags:?}");
    }
    // A graph whose march is exact ignores --step too.
    let exact = dir.path().join("exact.ron");
    let graph = drr::DEFAULT_GRAPH.replace("model: Trilinear, step_voxels: 0.5", "model: Exact");
    assert_ne!(
        graph,
        drr::DEFAULT_GRAPH,
        "the default graph's march changed"
    );
    std::fs::write(&exact, graph).unwrap();
    let out = run(dir.path(), &["exact.ron", "--step", "0.25", "-o", "g.npy"]);
    assert_success(&out);
    assert!(
        stderr(&out).contains("--step 0.25 is ignored: the graph's march is exact"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn summaries_name_the_files_count_in_the_plural_and_say_latency_and_throughput() {
    let dir = tempfile::tempdir().unwrap();
    let out = run(dir.path(), &["--num-angles", "3", "-o", "s.npy"]);
    assert_success(&out);
    let text = stdout(&out);
    assert!(
        text.contains("drr: 3 views of 32x32 from the 20x20x20 volume")
            && text.contains("1 brick\n"),
        "{text}"
    );
    assert!(
        text.contains("-> s.npy: float32 NPY, shape (3, 32, 32)"),
        "{text}"
    );
    assert!(!text.contains("s0000"), "{text}");
    assert!(
        // CPUs render one view a frame (batches are slower there): the latency is a view's.
        text.contains("latency ")
            && text.contains("per view (median of 2")
            && text.contains("views/s"),
        "{text}"
    );
    assert_eq!(files_in(dir.path()), ["ct.mha", "s.npy"]);
    let out = run(dir.path(), &["--num-angles", "3", "-o", "s.png"]);
    assert_success(&out);
    let text = stdout(&out);
    assert!(
        text.contains("-> 3 views s0000.png .. s0002.png: 16-bit PNG"),
        "{text}"
    );
    let out = run(dir.path(), &["-o", "one.png"]);
    let text = stdout(&out);
    assert!(
        text.contains("drr: 1 view of 32x32")
            && text.contains("latency ")
            && !text.contains("views/s"),
        "{text}"
    );
    assert!(text.contains("-> one.png: 16-bit PNG"), "{text}");
}

#[test]
fn the_default_ray_model_on_cpus_is_exact_and_the_summary_says_which_ran() {
    let dir = tempfile::tempdir().unwrap();
    let out = run(dir.path(), &["-o", "e.npy"]);
    assert_success(&out);
    assert!(
        stdout(&out).contains("ray model exact (the default where only CPUs render"),
        "{}",
        stdout(&out)
    );
    assert!(
        stdout(&out).contains("; voxels as int16\n"),
        "{}",
        stdout(&out)
    );
    // Naming the model keeps the graph's float32 storage (as the library does).
    let out = run(dir.path(), &["--algorithm", "exact", "-o", "x.npy"]);
    assert_success(&out);
    assert!(
        stdout(&out).contains("ray model exact\n"),
        "{}",
        stdout(&out)
    );
    // The default is the exact model: asking for it gives the image within int16's
    // quantisation (trilinear departs from it by far more).
    let (e, x) = (
        read_npy(&dir.path().join("e.npy")),
        read_npy(&dir.path().join("x.npy")),
    );
    let max = x.iter().copied().fold(0f32, f32::max);
    let diff = e
        .iter()
        .zip(&x)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(max > 0.1 && diff <= 1e-4 * max, "{diff} of {max}");
    let out = run(dir.path(), &["--algorithm", "trilinear", "-o", "t.npy"]);
    assert_success(&out);
    assert!(
        stdout(&out).contains("ray model trilinear, step 0.5 voxels\n"),
        "{}",
        stdout(&out)
    );
    // A graph file keeps its own model.
    let g = format!("{}/graphs/default.ron", env!("CARGO_MANIFEST_DIR"));
    let out = run(dir.path(), &[g.as_str(), "-o", "g.npy"]);
    assert_success(&out);
    assert!(
        stdout(&out).contains("ray model trilinear, step 0.5 voxels\n"),
        "{}",
        stdout(&out)
    );
}

#[test]
fn a_cold_kernel_cache_is_announced_and_bars_stay_off_a_pipe() {
    if crate::common::opencl().is_none() {
        eprintln!("skipped: no OpenCL device (the CPU reference builds no kernels)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let ct = write_ct(dir.path());
    let cache = tempfile::tempdir().unwrap();
    let out = drr_command(
        dir.path(),
        &[
            "render",
            "-I",
            ct,
            "--dim",
            "8 8",
            "--num-angles",
            "2",
            "-o",
            "k.npy",
        ],
    )
    .env("POCL_CACHE_DIR", cache.path())
    .output()
    .unwrap();
    assert_success(&out);
    let err = stderr(&out);
    assert!(err.contains("drr: building kernels for "), "{err}");
    // stderr is a pipe here: no progress bar, no carriage returns, no compiler chatter.
    assert!(!err.contains('\r') && !err.contains("[="), "{err:?}");
    assert!(!err.contains("warnings generated"), "{err}");
}
