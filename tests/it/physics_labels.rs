//! Materials from a label volume (`--label-volume`, `--label-materials`) and the scatter width
//! in mm (`--scatter-sigma-mm`), through the `drr` binary.

use std::path::Path;

use crate::common::binary::{assert_success, drr, f32s_le};
use crate::common::nifti::Nii;

use drr::physics::{Bins, Detector, DetectorKind, Material, Spectrum};

const INT16: (i16, i16) = (4, 16);
const UINT8: (i16, i16) = (2, 8);
const FLOAT32: (i16, i16) = (16, 32);

/// A NIfTI file of `dims` (1 mm voxels unless `spacing_mm`), voxels as `kind`.
fn nifti(path: &Path, dims: [usize; 3], spacing_mm: [f32; 3], kind: (i16, i16), v: &[f64]) {
    let mut n = Nii::new(dims, kind.0, kind.1);
    n.pixdim[1..4].copy_from_slice(&spacing_mm);
    let bytes: Vec<u8> = match kind {
        INT16 => v.iter().flat_map(|&x| (x as i16).to_le_bytes()).collect(),
        UINT8 => v.iter().map(|&x| x as u8).collect(),
        _ => v.iter().flat_map(|&x| (x as f32).to_le_bytes()).collect(),
    };
    std::fs::write(path, n.bytes(&bytes)).unwrap();
}

fn image(dir: &Path, args: &[&str]) -> Vec<f32> {
    let out = drr(dir, args);
    assert_success(&out);
    let name = args[args.iter().position(|&a| a == "-o").unwrap() + 1];
    f32s_le(&std::fs::read(dir.join(name)).unwrap())
}

/// A label volume drawn from the CT's own HU thresholds renders the threshold path's image (the
/// densities come from the same HU by the same f32 steps), with either density curve.
#[test]
fn labels_equal_thresholds_where_the_two_coincide() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [20, 18, 16];
    let hu: Vec<f64> = (0..dims.iter().product::<usize>())
        .map(|i| {
            let (x, y, z) = (i % 20, i / 20 % 18, i / 360);
            -1100.0 + ((x * 37 + y * 101 + z * 53) % 2300) as f64
        })
        .collect();
    let labels: Vec<f64> = hu
        .iter()
        .map(|&h| match h {
            h if h <= -800.0 => 10.0,
            h if h <= 350.0 => 20.0,
            _ => 30.0,
        })
        .collect();
    assert!([10.0, 20.0, 30.0].iter().all(|l| labels.contains(l)));
    nifti(
        &dir.path().join("ct.nii"),
        dims,
        [1.5, 1.5, 2.0],
        INT16,
        &hu,
    );
    nifti(
        &dir.path().join("seg.nii"),
        dims,
        [1.5, 1.5, 2.0],
        UINT8,
        &labels,
    );
    let base = [
        "render",
        "-I",
        "ct.nii",
        "--dim",
        "16 20",
        "--spectrum",
        "80kVp",
        "--bins",
        "16",
    ];
    for density in ["schneider", "linear"] {
        let by_hu = image(
            dir.path(),
            &[&base[..], &["--density", density, "-o", "hu.raw"]].concat(),
        );
        let by_label = image(
            dir.path(),
            &[
                &base[..],
                &["--density", density, "-o", "label.raw"],
                &["--label-volume", "seg.nii"],
                &[
                    "--label-materials",
                    "10=air,20=soft_tissue,30=bone_cortical",
                ],
            ]
            .concat(),
        );
        assert!(by_hu.iter().any(|&v| v > 0.5), "{by_hu:?}");
        // Bit for bit where both march per material; a one-pass march of the thresholds adds
        // the same densities in another order (within 2e-5, tests/it/onepass.rs).
        for (i, (l, h)) in by_label.iter().zip(&by_hu).enumerate() {
            assert!(
                (l - h).abs() <= 2e-5 * h.abs().max(1.0),
                "{density} pixel {i}: {l} vs {h}"
            );
        }
    }
}

/// -ln(I/I0) in float64 over every line of the 80 kVp spectrum, for line integrals of density
/// (g/cm³·mm) through `materials`.
fn expected(materials: &[&str], l: &[f64]) -> f64 {
    let tables: Vec<Material> = materials
        .iter()
        .map(|m| Material::builtin(m).unwrap())
        .collect();
    let mu: Vec<_> = tables.iter().map(|m| &m.mu_rho).collect();
    let bins = Bins::exact(
        &Spectrum::builtin("80kVp").unwrap(),
        &Detector::ideal(DetectorKind::EnergyIntegrating),
        &mu,
    )
    .unwrap();
    let mut four = [0.0; 4];
    four[..l.len()].copy_from_slice(l);
    bins.line_integral(&four)
}

/// A 20 mm cube of 0 HU soft tissue whose central 10 mm block is relabelled bone of 1.92 g/cm³:
/// parallel rays through the block cross 10 mm of each, those beside it 20 mm of tissue, and
/// the image is the float64 polychromatic sum over the spectrum's lines for those lengths.
#[test]
fn relabelling_a_region_as_bone_changes_the_image_as_predicted() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [20, 20, 20];
    let n: usize = dims.iter().product();
    let inside = |i: usize| {
        let c = [i % 20, i / 20 % 20, i / 400];
        c.iter().all(|&k| (5..15).contains(&k))
    };
    nifti(
        &dir.path().join("ct.nii"),
        dims,
        [1.0; 3],
        INT16,
        &vec![0.0; n],
    );
    let labels: Vec<f64> = (0..n).map(|i| if inside(i) { 2.0 } else { 1.0 }).collect();
    nifti(&dir.path().join("seg.nii"), dims, [1.0; 3], UINT8, &labels);
    let render = |map: &str, out: &str| {
        image(
            dir.path(),
            &[
                "render",
                "-I",
                "ct.nii",
                "--parallel",
                "--dim",
                "8 8",
                "--detector-size",
                "40 40",
                "--spectrum",
                "80kVp",
                "--bins",
                "64",
                "--label-volume",
                "seg.nii",
                "--label-materials",
                map,
                "-o",
                out,
            ],
        )
    };
    let tissue = render("1=soft_tissue,2=soft_tissue", "tissue.raw");
    let bone = render("1=soft_tissue,2=bone_cortical:1.92", "bone.raw");
    // Schneider's density at 0 HU: 1.030 g/cm³.
    let all_tissue = expected(&["soft_tissue"], &[1.03 * 20.0]);
    let half_bone = expected(
        &["soft_tissue", "bone_cortical"],
        &[1.03 * 10.0, 1.92 * 10.0],
    );
    assert!(half_bone > 1.3 * all_tissue, "{half_bone} vs {all_tissue}");
    for r in 0..8 {
        for c in 0..8 {
            // Pixel centres at ±2.5 mm cross the block, at ±7.5 mm only tissue, beyond ±10 mm
            // nothing.
            let off = |k: usize| (k as f64 - 3.5).abs() * 5.0;
            let (a, b) = (off(r), off(c));
            let (want_tissue, want_bone) = if a > 10.0 || b > 10.0 {
                (0.0, 0.0)
            } else if a < 5.0 && b < 5.0 {
                (all_tissue, half_bone)
            } else {
                (all_tissue, all_tissue)
            };
            let (t, h) = (tissue[r * 8 + c] as f64, bone[r * 8 + c] as f64);
            assert!(
                (t - want_tissue).abs() <= 5e-4 * want_tissue + 1e-6,
                "({r}, {c}): {t} vs {want_tissue}"
            );
            assert!(
                (h - want_bone).abs() <= 5e-4 * want_bone + 1e-6,
                "({r}, {c}): {h} vs {want_bone}"
            );
        }
    }
}

/// Label volumes that do not fit the CT, labels the mapping lacks, voxels that are not labels
/// and label flags without a spectrum exit 2 with a message naming the problem.
#[test]
fn bad_label_inputs_exit_2_with_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name);
    let dims = [8, 8, 6];
    let n: usize = dims.iter().product();
    nifti(&p("ct.nii"), dims, [1.0; 3], INT16, &vec![40.0; n]);
    let mut labels = vec![1.0; n];
    labels[5] = 7.0;
    labels[9] = 7.0;
    labels[11] = 9.0;
    nifti(&p("seg.nii"), dims, [1.0; 3], UINT8, &labels);
    nifti(&p("small.nii"), [8, 8, 5], [1.0; 3], UINT8, &vec![1.0; 320]);
    nifti(
        &p("coarse.nii"),
        dims,
        [1.0, 1.0, 1.2],
        UINT8,
        &vec![1.0; n],
    );
    let mut half = vec![1.0; n];
    half[3] = 0.5;
    nifti(&p("float.nii"), dims, [1.0; 3], FLOAT32, &half);
    let run = |extra: &[&str]| {
        let base = ["render", "-I", "ct.nii", "--dim", "8 8", "-o", "x.raw"];
        drr(dir.path(), &[&base[..], extra].concat())
    };
    let spectrum = ["--spectrum", "80kVp", "--bins", "4"];
    let map = ["--label-materials", "1=soft_tissue,7=bone_cortical,9=air"];
    for (extra, needles) in [
        (
            [&spectrum[..], &["--label-volume", "small.nii"], &map].concat(),
            &[
                "--label-volume",
                "dims 8x8x5",
                "dims 8x8x6",
                "the dims differ",
            ][..],
        ),
        (
            [&spectrum[..], &["--label-volume", "coarse.nii"], &map].concat(),
            &[
                "spacing 1 x 1 x 1.2 mm",
                "spacing 1 x 1 x 1 mm",
                "apart, beyond 0.010 mm",
            ][..],
        ),
        (
            [
                &spectrum[..],
                &[
                    "--label-volume",
                    "seg.nii",
                    "--label-materials",
                    "1=soft_tissue",
                ],
            ]
            .concat(),
            &[
                "--label-materials: label 7 (2 voxels), label 9 (1 voxel) in the label volume are not listed (listed: 1)",
            ][..],
        ),
        (
            [&spectrum[..], &["--label-volume", "float.nii"], &map].concat(),
            &["--label-volume", "holds 0.5, not an integer label"][..],
        ),
        (
            [&["--label-volume", "seg.nii"][..], &map].concat(),
            &["--spectrum"][..],
        ),
        (
            [
                &spectrum[..],
                &["--label-volume", "seg.nii", "--label-materials", "1=wood"],
            ]
            .concat(),
            &["--label-materials", "no built-in material `wood`"][..],
        ),
        (
            [
                &spectrum[..],
                &["--label-volume", "seg.nii", "--materials", "air"],
                &map,
            ]
            .concat(),
            &["--materials", "--label-materials"][..],
        ),
        (
            [&spectrum[..], &["--label-volume", "missing.nii"], &map].concat(),
            &["missing.nii"][..],
        ),
    ] {
        let out = run(&extra);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra:?}: {err}");
        for needle in needles {
            assert!(err.contains(needle), "{extra:?}: no {needle:?} in {err}");
        }
        assert!(!err.contains("panicked"), "{extra:?}: {err}");
    }
}

/// The scatter of a smooth blob (I/I0 with scatter minus without) at 32² and 64² pixels over
/// the same detector: with the width in mm the 64² profile, averaged 2x2, is the 32² one; with
/// the same width in pixels it is not (at 64² it is half as wide in mm). The source is the
/// primary, which the kernel spreads linearly: p ln(1/p) would add the primary's own
/// difference between the resolutions (its voxel-scale structure, squared) to the kernel's.
#[test]
fn the_same_width_in_mm_gives_the_same_scatter_at_two_resolutions() {
    let dir = tempfile::tempdir().unwrap();
    let dims = [40, 40, 20];
    let blob: Vec<f64> = (0..dims.iter().product::<usize>())
        .map(|i| {
            let (x, y, z) = ((i % 40) as f64, (i / 40 % 40) as f64, (i / 1600) as f64);
            let r2 =
                ((x - 19.5) * 4.0).powi(2) + ((y - 19.5) * 4.0).powi(2) + ((z - 9.5) * 8.0).powi(2);
            (-1000.0 + 1100.0 * (-r2 / (2.0 * 45.0f64.powi(2))).exp()).round()
        })
        .collect();
    nifti(&dir.path().join("blob.nii"), dims, [4.0; 3], INT16, &blob);
    let scatter = |dim: usize, width: &[&str], out: &str| -> Vec<f64> {
        let d = format!("{dim} {dim}");
        let base = [
            "render",
            "-I",
            "blob.nii",
            "--dim",
            &d,
            "--detector-size",
            "400 400",
            "--exponential",
            "-o",
        ];
        let plain = image(dir.path(), &[&base[..], &[out]].concat());
        let with = image(
            dir.path(),
            &[
                &base[..],
                &[out, "--scatter", "0.5", "--scatter-source", "primary"],
                width,
            ]
            .concat(),
        );
        with.iter()
            .zip(&plain)
            .map(|(a, b)| (a - b) as f64)
            .collect()
    };
    let binned = |fine: &[f64]| -> Vec<f64> {
        (0..32 * 32)
            .map(|i| {
                let (r, c) = (2 * (i / 32), 2 * (i % 32));
                (fine[r * 64 + c]
                    + fine[r * 64 + c + 1]
                    + fine[(r + 1) * 64 + c]
                    + fine[(r + 1) * 64 + c + 1])
                    / 4.0
            })
            .collect()
    };
    let worst = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    };
    let coarse = scatter(32, &["--scatter-sigma-mm", "40"], "mm32.raw");
    let fine = binned(&scatter(64, &["--scatter-sigma-mm", "40"], "mm64.raw"));
    // 0.5 in the open field (S = SPR P), under 0.25 behind the blob.
    let (low, high) = coarse
        .iter()
        .fold((1.0f64, 0.0f64), |(l, h), &v| (l.min(v), h.max(v)));
    assert!(low < 0.25 && (high - 0.5).abs() < 1e-3, "{low} {high}");
    let mm = worst(&coarse, &fine);
    assert!(mm < 0.01 * high, "{mm} vs {high}");
    // 40 mm is 3.2 pixels of 12.5 mm at 32²: the same 3.2 pixels at 64² is 20 mm.
    let px = worst(
        &coarse,
        &binned(&scatter(64, &["--scatter-sigma", "3.2"], "px64.raw")),
    );
    assert!(px > 5.0 * mm, "pixels {px} vs mm {mm}");
}

/// The width in mm and in pixels exclude each other; widths beyond the kernel's 200 pixels are
/// named in both units.
#[test]
fn bad_scatter_widths_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let base = [
        "render",
        "--phantom",
        "16 16 12",
        "--dim",
        "16 16",
        "-o",
        "s.raw",
    ];
    for (extra, needle) in [
        (
            &[
                "--scatter",
                "0.5",
                "--scatter-sigma",
                "3",
                "--scatter-sigma-mm",
                "30",
            ][..],
            "--scatter-sigma-mm",
        ),
        (
            &["--scatter", "0.5", "--scatter-sigma-mm", "8000"][..],
            "--scatter-sigma-mm: 8000 mm is 213.3 pixels of 37.5 mm; at most 200 pixels",
        ),
        (&["--scatter-sigma-mm", "30"][..], "--scatter"),
    ] {
        let out = drr(dir.path(), &[&base[..], extra].concat());
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(needle), "{extra:?}: {err}");
    }
}

/// A scene file's `label_materials` (path relative to the scene) renders what the flags do;
/// a bad entry is named with its line and column.
#[test]
fn a_scene_names_the_label_volume_and_its_materials() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    let dims = [12, 12, 10];
    let n: usize = dims.iter().product();
    let hu: Vec<f64> = (0..n).map(|i| [-900.0, 40.0, 900.0][i % 7 % 3]).collect();
    let labels: Vec<f64> = (0..n).map(|i| (i % 5 % 3) as f64).collect();
    nifti(&data.join("ct.nii"), dims, [2.0; 3], INT16, &hu);
    nifti(&data.join("seg.nii"), dims, [2.0; 3], UINT8, &labels);
    let scene = |labels: &str| {
        format!(
            "(\n version: 1,\n volume: File(\"ct.nii\"),\n label_materials: (\n  path: \"seg.nii\",\n  \
             labels: [{labels}],\n ),\n views: [ConeBeam(dim: (10, 12), detector_size_mm: (60, 72), \
             isocenter_mm: (11, 11, 9))],\n)\n"
        )
    };
    let good = "(label: 0, material: \"air\"), (label: 1, material: \"water\"), \
                (label: 2, material: \"bone_cortical\", density_g_cm3: 1.92)";
    std::fs::write(data.join("s.ron"), scene(good)).unwrap();
    let spectrum = ["--spectrum", "100kVp", "--bins", "8"];
    let by_scene = image(
        dir.path(),
        &[
            &["render", "--scene", "data/s.ron", "-o", "a.raw"][..],
            &spectrum,
        ]
        .concat(),
    );
    let by_flags = image(
        dir.path(),
        &[
            &[
                "render",
                "-I",
                "data/ct.nii",
                "--dim",
                "10 12",
                "--detector-size",
                "60 72",
            ][..],
            &[
                "--isocenter",
                "11 11 9",
                "-o",
                "b.raw",
                "--label-volume",
                "data/seg.nii",
            ],
            &["--label-materials", "0=air,1=water,2=bone_cortical:1.92"],
            &spectrum,
        ]
        .concat(),
    );
    assert!(by_flags.iter().any(|&v| v > 0.1), "{by_flags:?}");
    assert_eq!(by_scene, by_flags);
    std::fs::write(
        data.join("bad.ron"),
        scene("(label: 0, material: \"air\"), (label: 0, material: \"water\")"),
    )
    .unwrap();
    let out = drr(
        dir.path(),
        &[
            &["render", "--scene", "data/bad.ron", "-o", "c.raw"][..],
            &spectrum,
        ]
        .concat(),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("bad.ron:6:")
            && err.contains("label_materials.labels: label 0 is listed twice"),
        "{err}"
    );
    // Without a spectrum the scene's labels have nothing to do.
    let out = drr(
        dir.path(),
        &["render", "--scene", "data/s.ron", "-o", "d.raw"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("label_materials need --spectrum"), "{err}");
}
