//! What `drr render` writes beyond the float formats (issue 18): PGM, DICOM RT Image (read back
//! through dicom-rs and, where installed, dcmtk's dcmdump), and plastimatch's --subwindow,
//! --intensity-scale, --autoscale and --geometry-only.

use std::path::Path;
use std::process::Output;

use dicom_dictionary_std::{tags, uids};

use crate::common::binary::{assert_success, drr, files_in, read_npy};

/// A small phantom on a 20x24 detector of 15 mm pixels, rendered exactly on the CPUs.
fn run(dir: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "render",
        "--phantom",
        "24 24 16",
        "--dim",
        "20 24",
        "--detector-size",
        "300 360",
        "--algorithm",
        "exact",
        "--devices",
        "cpu",
    ];
    args.extend(extra);
    let out = drr(dir, &args);
    assert_success(&out);
    out
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn png16(path: &Path) -> (u32, u32, Vec<u16>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let px = buf[..info.buffer_size()]
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    (info.width, info.height, px)
}

#[test]
fn pgm_holds_the_pngs_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let out = run(dir.path(), &["-o", "a.pgm"]);
    assert!(
        stdout(&out).contains("-> a.pgm: 16-bit PGM, window ["),
        "{}",
        stdout(&out)
    );
    run(dir.path(), &["-o", "a.png"]);
    let pgm = std::fs::read(dir.path().join("a.pgm")).unwrap();
    // P5, a comment with the window, "COLS ROWS", maxval, then big-endian 16-bit samples.
    let text = String::from_utf8_lossy(&pgm[..128]).into_owned();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("P5"));
    let window = lines.next().unwrap();
    assert!(window.starts_with("# drr:window "), "{window}");
    let header: Vec<&str> = lines.filter(|l| !l.starts_with('#')).take(2).collect();
    assert_eq!(header, ["24 20", "65535"]);
    let pixels = &pgm[pgm.len() - 20 * 24 * 2..];
    let pgm_px: Vec<u16> = pixels
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    let (w, h, png_px) = png16(&dir.path().join("a.png"));
    assert_eq!((w, h), (24, 20));
    assert_eq!(pgm_px, png_px);
    assert_eq!(pgm_px.iter().max(), Some(&65535));
}

#[test]
fn dicom_rt_images_carry_the_values_and_the_geometry() {
    let dir = tempfile::tempdir().unwrap();
    let geometry = [
        "--num-angles",
        "2",
        "--gantry-angle",
        "90",
        "--sad",
        "900",
        "--sid",
        "1400",
    ];
    let mut args = geometry.to_vec();
    args.extend(["-o", "d.dcm"]);
    let out = run(dir.path(), &args);
    assert!(
        stdout(&out).contains("-> 2 views d0000.dcm .. d0001.dcm: DICOM RT Image"),
        "{}",
        stdout(&out)
    );
    let mut args = geometry.to_vec();
    args.extend(["-o", "d.npy"]);
    run(dir.path(), &args);
    let floats = read_npy(&dir.path().join("d.npy"));

    let mut uids = Vec::new();
    for view in 0..2 {
        let path = dir.path().join(format!("d{view:04}.dcm"));
        let obj = dicom_object::open_file(&path).unwrap();
        let text = |tag| {
            obj.element(tag)
                .unwrap()
                .to_str()
                .unwrap()
                .trim()
                .to_string()
        };
        let float = |tag| obj.element(tag).unwrap().to_float64().unwrap();
        let floats_of = |tag| obj.element(tag).unwrap().to_multi_float64().unwrap();
        assert_eq!(text(tags::SOP_CLASS_UID), uids::RT_IMAGE_STORAGE);
        assert_eq!(text(tags::MODALITY), "RTIMAGE");
        assert_eq!(text(tags::RT_IMAGE_PLANE), "NORMAL");
        assert_eq!(
            obj.element(tags::ROWS).unwrap().to_int::<u16>().unwrap(),
            20
        );
        assert_eq!(
            obj.element(tags::COLUMNS).unwrap().to_int::<u16>().unwrap(),
            24
        );
        assert_eq!(float(tags::RT_IMAGE_SID), 1400.0);
        assert_eq!(float(tags::RADIATION_MACHINE_SAD), 900.0);
        // drr's (plastimatch's) gantry 90 and 270 are IEC 61217's 0 and 180.
        assert_eq!(float(tags::GANTRY_ANGLE), [0.0, 180.0][view]);
        let near = |got: Vec<f64>, want: &[f64]| {
            assert_eq!(got.len(), want.len());
            let off = got.iter().zip(want).map(|(a, b)| (a - b).abs());
            assert!(off.fold(0.0, f64::max) < 1e-9, "{got:?} {want:?}");
        };
        near(floats_of(tags::IMAGE_PLANE_PIXEL_SPACING), &[15.0, 15.0]);
        // The first pixel's centre, in the receptor frame centred on the central ray.
        near(floats_of(tags::RT_IMAGE_POSITION), &[-172.5, 142.5]);
        near(floats_of(tags::ISOCENTER_POSITION), &[0.0, 0.0, 0.0]);
        assert_eq!(text(tags::INSTANCE_NUMBER), (view + 1).to_string());
        // Stored values times the rescale are the rendered values, to within half a step.
        let slope = float(tags::RESCALE_SLOPE);
        let intercept = float(tags::RESCALE_INTERCEPT);
        let stored: Vec<u16> = obj
            .element(tags::PIXEL_DATA)
            .unwrap()
            .to_bytes()
            .unwrap()
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        let rendered = &floats[view * 480..(view + 1) * 480];
        assert_eq!(stored.len(), 480);
        assert!(rendered.iter().any(|&v| v > 1.0));
        for (&s, &v) in stored.iter().zip(rendered) {
            let back = s as f64 * slope + intercept;
            assert!((back - v as f64).abs() <= 0.5 * slope + 1e-6, "{back} {v}");
        }
        uids.push((
            text(tags::STUDY_INSTANCE_UID),
            text(tags::SERIES_INSTANCE_UID),
            text(tags::SOP_INSTANCE_UID),
        ));
    }
    // One study and series; an instance each.
    assert_eq!((&uids[0].0, &uids[0].1), (&uids[1].0, &uids[1].1));
    assert_ne!(uids[0].2, uids[1].2);

    // A second, independent reader: dcmtk.
    match std::process::Command::new("dcmdump")
        .arg(dir.path().join("d0001.dcm"))
        .output()
    {
        Ok(dump) => {
            assert!(
                dump.status.success(),
                "{}",
                String::from_utf8_lossy(&dump.stderr)
            );
            let text = String::from_utf8_lossy(&dump.stdout);
            for want in [
                "(0008,0016) UI =RTImageStorage",
                "(3002,0026) DS [1400]",
                "(3002,0022) DS [900]",
                "(300a,011e) DS [180]",
                "(3002,0011) DS [15\\15]",
                "(0028,0010) US 20",
                "(0028,0011) US 24",
            ] {
                assert!(text.contains(want), "dcmdump lacks {want}:\n{text}");
            }
            assert!(!text.to_lowercase().contains("error"), "{text}");
        }
        Err(e) if std::env::var_os("CI").is_none() => {
            eprintln!("dcmdump not run ({e}): install dcmtk for the second reader");
        }
        Err(e) => panic!("dcmdump: {e} (.ci/run installs dcmtk)"),
    }
}

#[test]
fn a_subwindow_is_that_part_of_the_full_detector() {
    let dir = tempfile::tempdir().unwrap();
    run(dir.path(), &["-o", "full.npy", "--gantry-angle", "30"]);
    let out = run(
        dir.path(),
        &[
            "-o",
            "sub.npy",
            "--gantry-angle",
            "30",
            "--subwindow",
            "3 12 5 20",
        ],
    );
    assert!(stdout(&out).contains("1 view of 10x16"), "{}", stdout(&out));
    let full = read_npy(&dir.path().join("full.npy"));
    let sub = read_npy(&dir.path().join("sub.npy"));
    assert_eq!(sub.len(), 10 * 16);
    for r in 0..10 {
        for c in 0..16 {
            let (a, b) = (sub[r * 16 + c], full[(r + 3) * 24 + c + 5]);
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                "({r}, {c}): {a} {b}"
            );
        }
    }
    assert!(sub.iter().any(|&v| v > 1.0));
    // Past the detector: bad input, exit 2, naming the flag.
    let out = drr(
        dir.path(),
        &[
            "render",
            "--dim",
            "20 24",
            "--subwindow",
            "0 20 0 5",
            "-o",
            "x.npy",
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("--subwindow \"0 20 0 5\"") && stderr(&out).contains("rows 0..=19"),
        "{}",
        stderr(&out)
    );
    let out = drr(dir.path(), &["render", "--subwindow", "5 2 0 1"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("R1 <= R2"), "{}", stderr(&out));
}

#[test]
fn intensity_scale_and_autoscale_map_the_values() {
    let dir = tempfile::tempdir().unwrap();
    run(dir.path(), &["-o", "plain.npy"]);
    run(
        dir.path(),
        &["-o", "scaled.npy", "--intensity-scale", "2.5"],
    );
    run(dir.path(), &["-o", "auto.npy", "--autoscale"]);
    run(
        dir.path(),
        &[
            "-o",
            "range.npy",
            "--autoscale",
            "--autoscale-range",
            "-1 1",
        ],
    );
    let plain = read_npy(&dir.path().join("plain.npy"));
    let scaled = read_npy(&dir.path().join("scaled.npy"));
    for (a, b) in plain.iter().zip(&scaled) {
        assert_eq!(a * 2.5, *b);
    }
    let (min, max) = plain
        .iter()
        .fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    assert!(max > min);
    for (name, [lo, hi]) in [("auto.npy", [0.0f32, 255.0]), ("range.npy", [-1.0, 1.0])] {
        let auto = read_npy(&dir.path().join(name));
        for (p, a) in plain.iter().zip(&auto) {
            let want = lo + (p - min) * (hi - lo) / (max - min);
            assert!((a - want).abs() <= 1e-4 * (hi - lo), "{name}: {a} {want}");
        }
        let got_max = auto.iter().copied().fold(f32::MIN, f32::max);
        let got_min = auto.iter().copied().fold(f32::MAX, f32::min);
        assert!(
            (got_min - lo).abs() < 1e-5 && (got_max - hi).abs() < 1e-3,
            "{name}"
        );
    }
    // --autoscale-range alone means nothing: clap refuses it.
    let out = drr(dir.path(), &["render", "--autoscale-range", "0 1"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--autoscale"), "{}", stderr(&out));
}

#[test]
fn geometry_only_writes_the_sidecars_a_render_would_and_no_image() {
    let dir = tempfile::tempdir().unwrap();
    let out = run(
        dir.path(),
        &["-o", "g.png", "--num-angles", "3", "--geometry-only"],
    );
    assert!(
        stdout(&out).contains("geometry of 3 views") && stdout(&out).contains("nothing rendered"),
        "{}",
        stdout(&out)
    );
    assert!(
        stderr(&out)
            .contains("--devices, --algorithm are ignored: --geometry-only renders nothing"),
        "{}",
        stderr(&out)
    );
    assert_eq!(
        files_in(dir.path()),
        ["g0000.json", "g0001.json", "g0002.json"]
    );
    let only: Vec<serde_json::Value> = (0..3)
        .map(|i| {
            let b = std::fs::read(dir.path().join(format!("g{i:04}.json"))).unwrap();
            serde_json::from_slice(&b).unwrap()
        })
        .collect();
    let sub = tempfile::tempdir().unwrap();
    run(
        sub.path(),
        &["-o", "g.png", "--num-angles", "3", "--geometry-sidecar"],
    );
    for (i, json) in only.iter().enumerate() {
        let b = std::fs::read(sub.path().join(format!("g{i:04}.json"))).unwrap();
        let rendered: serde_json::Value = serde_json::from_slice(&b).unwrap();
        assert_eq!(json, &rendered, "view {i}");
        assert_eq!(json["rows"], 20);
    }
}
