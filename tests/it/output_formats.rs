//! Every output format written and decoded again, pixel for pixel, orientation included: row 0
//! of `Image::data` is the image's top row and the first row stored (PFM: the last, as its
//! standard says). Batches, refusals and atomic writes.

use crate::common::binary::{f32s_le, files_in};
use std::collections::HashMap;
use std::path::Path;

use drr::output::{self, OutputOptions};
use drr::{Image, ImageKind};

/// Distinct, exactly representable values, so a transposed or flipped image cannot pass.
fn image(rows: usize, cols: usize, offset: f32) -> Image {
    let data = (0..rows * cols)
        .map(|i| offset + (i / cols) as f32 * 10.0 + (i % cols) as f32 + 0.25)
        .collect();
    Image {
        rows,
        cols,
        kind: ImageKind::LineIntegral,
        window: None,
        data,
    }
}

fn decode_png(bytes: &[u8]) -> (usize, usize, Vec<u16>, HashMap<String, String>) {
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let text = reader
        .info()
        .uncompressed_latin1_text
        .iter()
        .map(|t| (t.keyword.clone(), t.text.clone()))
        .collect();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Grayscale);
    assert_eq!(info.bit_depth, png::BitDepth::Sixteen);
    let px = buf[..info.buffer_size()]
        .chunks_exact(2)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect();
    (info.height as usize, info.width as usize, px, text)
}

fn png_expected(img: &Image, (lo, hi): (f32, f32)) -> Vec<u16> {
    img.data
        .iter()
        .map(|&v| (((v - lo) / (hi - lo)).clamp(0.0, 1.0) * 65535.0).round() as u16)
        .collect()
}

#[test]
fn png_keeps_orientation_and_states_its_window() {
    let dir = tempfile::tempdir().unwrap();
    let img = image(3, 5, 0.0);
    let path = dir.path().join("a.png");
    let what = output::write_image(&path, &img).unwrap();
    assert!(what.contains("PNG") && what.contains("window"), "{what}");
    let (rows, cols, px, text) = decode_png(&std::fs::read(&path).unwrap());
    assert_eq!((rows, cols), (3, 5));
    assert_eq!(px, png_expected(&img, (img.min(), img.max())));
    // Top-left is the minimum, bottom-right the maximum.
    assert_eq!((px[0], px[14]), (0, 65535));
    assert_eq!(
        text["drr:window"],
        format!("{} {}", img.min(), img.max()),
        "the window is stated"
    );
    assert_eq!(text["drr:kind"], "LineIntegral");
}

#[test]
fn tiff_is_float32_one_page_top_row_first() {
    let dir = tempfile::tempdir().unwrap();
    let img = image(4, 7, -3.0);
    for ext in ["tif", "tiff", "TIF"] {
        let path = dir.path().join(format!("a.{ext}"));
        let what = output::write_image(&path, &img).unwrap();
        assert!(what.contains("TIFF"), "{what}");
        let mut dec =
            tiff::decoder::Decoder::new(std::io::Cursor::new(std::fs::read(&path).unwrap()))
                .unwrap();
        assert_eq!(dec.dimensions().unwrap(), (7, 4), "(width, height)");
        assert_eq!(dec.colortype().unwrap(), tiff::ColorType::Gray(32));
        match dec.read_image().unwrap() {
            tiff::decoder::DecodingResult::F32(v) => assert_eq!(v, img.data),
            _ => panic!("not float32"),
        }
        assert!(!dec.more_images(), "one page");
    }
}

#[test]
fn pfm_is_little_endian_bottom_row_first() {
    let dir = tempfile::tempdir().unwrap();
    let img = image(3, 4, 1.0);
    let path = dir.path().join("a.pfm");
    output::write_image(&path, &img).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let header = b"Pf\n4 3\n-1.0\n";
    assert_eq!(&bytes[..header.len()], header);
    let px = f32s_le(&bytes[header.len()..]);
    assert_eq!(px.len(), 12);
    for file_row in 0..3 {
        let image_row = 2 - file_row;
        assert_eq!(
            &px[file_row * 4..file_row * 4 + 4],
            &img.data[image_row * 4..image_row * 4 + 4],
            "file row {file_row} is image row {image_row}"
        );
    }
}

/// Parses an NPY 1.0 file: (header dict, data).
fn parse_npy(bytes: &[u8]) -> (String, Vec<f32>) {
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00", "magic, version 1.0");
    let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    assert_eq!((10 + len) % 64, 0, "data aligned to 64 bytes");
    let header = std::str::from_utf8(&bytes[10..10 + len]).unwrap();
    assert!(header.ends_with('\n'));
    (header.trim_end().to_string(), f32s_le(&bytes[10 + len..]))
}

#[test]
fn npy_single_and_batch() {
    let dir = tempfile::tempdir().unwrap();
    let img = image(3, 5, 0.0);
    let path = dir.path().join("a.npy");
    output::write_image(&path, &img).unwrap();
    let (header, data) = parse_npy(&std::fs::read(&path).unwrap());
    assert_eq!(
        header,
        "{'descr': '<f4', 'fortran_order': False, 'shape': (3, 5), }"
    );
    assert_eq!(data, img.data, "C order, row 0 first");

    let views = [image(3, 5, 0.0), image(3, 5, 100.0)];
    let path = dir.path().join("views.npy");
    let what = output::write_batch(&path, &views, &OutputOptions::default()).unwrap();
    assert!(what.contains("(2, 3, 5)"), "{what}");
    let (header, data) = parse_npy(&std::fs::read(&path).unwrap());
    assert!(header.contains("'shape': (2, 3, 5)"), "{header}");
    assert_eq!(
        data,
        [views[0].data.clone(), views[1].data.clone()].concat()
    );
    assert_eq!(
        files_in(dir.path()),
        ["a.npy", "views.npy"],
        "one file per batch"
    );

    // Views of different shapes cannot share one array.
    let err = output::write_batch(
        &dir.path().join("bad.npy"),
        &[image(3, 5, 0.0), image(5, 3, 0.0)],
        &OutputOptions::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("one shape"), "{err}");
}

fn parse_mhd(text: &str) -> HashMap<String, String> {
    text.lines()
        .filter_map(|l| l.split_once(" = "))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect()
}

#[test]
fn raw_with_metaimage_header() {
    let dir = tempfile::tempdir().unwrap();
    let img = image(3, 5, 2.0);
    let path = dir.path().join("film.raw");
    let opts = OutputOptions {
        pixel_pitch_mm: Some([0.5, 0.25]),
        ..OutputOptions::default()
    };
    let what = output::write_image_with(&path, &img, &opts).unwrap();
    assert!(what.contains("film.mhd"), "{what}");
    assert_eq!(files_in(dir.path()), ["film.mhd", "film.raw"]);
    assert_eq!(f32s_le(&std::fs::read(&path).unwrap()), img.data);
    let text = std::fs::read_to_string(dir.path().join("film.mhd")).unwrap();
    let h = parse_mhd(&text);
    assert_eq!(h["ObjectType"], "Image");
    assert_eq!(h["NDims"], "2");
    assert_eq!(h["DimSize"], "5 3", "columns first");
    assert_eq!(h["ElementType"], "MET_FLOAT");
    assert_eq!(h["ElementSpacing"], "0.25 0.5", "column pitch first");
    assert_eq!(h["BinaryDataByteOrderMSB"], "False");
    assert_eq!(h["ElementDataFile"], "film.raw");
    assert!(
        text.trim_end().ends_with("ElementDataFile = film.raw"),
        "ElementDataFile comes last"
    );

    // Without a pitch there is no spacing line.
    output::write_image(&dir.path().join("b.raw"), &img).unwrap();
    let h = parse_mhd(&std::fs::read_to_string(dir.path().join("b.mhd")).unwrap());
    assert!(!h.contains_key("ElementSpacing"));
}

#[test]
fn batches_name_one_file_per_view() {
    let dir = tempfile::tempdir().unwrap();
    let views: Vec<Image> = (0..3).map(|k| image(2, 3, 100.0 * k as f32)).collect();
    let opts = OutputOptions::default();

    let what = output::write_batch(&dir.path().join("drr.png"), &views, &opts).unwrap();
    assert!(what.starts_with("3 views"), "{what}");
    // One window across the views: view 0 holds the minimum, view 2 the maximum.
    let window = (views[0].min(), views[2].max());
    for (k, v) in views.iter().enumerate() {
        let (_, _, px, _) =
            decode_png(&std::fs::read(dir.path().join(format!("drr{k:04}.png"))).unwrap());
        assert_eq!(px, png_expected(v, window), "view {k}");
    }

    output::write_batch(&dir.path().join("f.pfm"), &views, &opts).unwrap();
    output::write_batch(&dir.path().join("t.tif"), &views, &opts).unwrap();
    output::write_batch(&dir.path().join("r.raw"), &views, &opts).unwrap();
    let h = parse_mhd(&std::fs::read_to_string(dir.path().join("r0002.mhd")).unwrap());
    assert_eq!(h["ElementDataFile"], "r0002.raw");
    assert_eq!(
        f32s_le(&std::fs::read(dir.path().join("r0001.raw")).unwrap()),
        views[1].data
    );
    let mut expected: Vec<String> = ["drr", "f", "t", "r"]
        .iter()
        .zip(["png", "pfm", "tif", "raw"])
        .flat_map(|(s, e)| (0..3).map(move |k| format!("{s}{k:04}.{e}")))
        .chain((0..3).map(|k| format!("r{k:04}.mhd")))
        .collect();
    expected.sort();
    assert_eq!(files_in(dir.path()), expected);
    assert_eq!(
        output::batch_path(Path::new("out/drr.png"), 12),
        Path::new("out/drr0012.png")
    );
}

#[test]
fn unknown_extensions_list_the_supported_ones() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["a.jpg", "noext"] {
        let err = output::write_image(&dir.path().join(name), &image(2, 2, 0.0)).unwrap_err();
        let msg = err.to_string();
        for ext in [".png", ".tif", ".tiff", ".pfm", ".npy", ".raw"] {
            assert!(msg.contains(ext), "{msg} lacks {ext}");
        }
        assert!(msg.contains(name), "{msg} names the file");
    }
    assert!(files_in(dir.path()).is_empty());
}

#[test]
fn non_finite_images_are_never_written() {
    let dir = tempfile::tempdir().unwrap();
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut img = image(3, 4, 0.0);
        img.data[6] = bad;
        for ext in output::SUPPORTED {
            let path = dir.path().join(format!("bad.{ext}"));
            let err = output::write_image(&path, &img).unwrap_err();
            assert!(err.to_string().contains("(1, 2)"), "{err}");
            // A batch with one bad view writes none of them.
            let views = [image(3, 4, 0.0), img.clone()];
            output::write_batch(&path, &views, &OutputOptions::default()).unwrap_err();
        }
    }
    assert!(
        files_in(dir.path()).is_empty(),
        "{:?}",
        files_in(dir.path())
    );
}

#[test]
fn writes_are_atomic() {
    let dir = tempfile::tempdir().unwrap();
    let img = image(3, 4, 0.0);
    for ext in output::SUPPORTED {
        let path = dir.path().join(format!("x.{ext}"));
        output::write_image(&path, &img).unwrap();
        // Overwriting replaces the file whole.
        output::write_image(&path, &image(3, 4, 7.0)).unwrap();
    }
    let left = files_in(dir.path());
    assert!(
        left.iter().all(|n| !n.starts_with('.')),
        "temporary files left behind: {left:?}"
    );
    assert_eq!(left.len(), output::SUPPORTED.len() + 1, "{left:?}");

    // A missing directory: the error names the path and nothing is created.
    let missing = dir.path().join("no/such/dir");
    for ext in output::SUPPORTED {
        let path = missing.join(format!("x.{ext}"));
        let err = output::write_image(&path, &img).unwrap_err();
        assert!(
            err.to_string().contains(&path.display().to_string()),
            "{err}"
        );
        output::write_batch(&path, std::slice::from_ref(&img), &OutputOptions::default())
            .unwrap_err();
    }
    assert!(!dir.path().join("no").exists());
    assert_eq!(files_in(dir.path()), left);
}
