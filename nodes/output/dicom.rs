//! DICOM output: one RT Image (`.dcm`) per view, through dicom-rs, with the geometry in the tags
//! radiotherapy viewers read. Pixels are 16-bit unsigned; Rescale Slope and Intercept map them
//! back to the rendered values (to within half a slope), and the window is the PNG's.
//!
//! Frames (DICOM PS3.3 C.8.8.2, IEC 61217): the image receptor's x runs along a row (increasing
//! column), its y against increasing row (up the image), its origin where the central ray meets
//! the detector. RT Image Position is the first pixel's centre in that frame. The gantry angle
//! is IEC's: 0 with the source anterior, 90 on the patient's left, for a head-first supine
//! patient, i.e. (90 - drr's plastimatch-style angle) mod 360.

use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, Tag, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

use crate::geometry::{ConeBeam, Projection, Source, Vec3, dot, norm, normalize, scale, sub};
use crate::render::Image;

/// The geometry and labels an RT Image states for one view.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RtImageGeometry {
    /// RT Image SID: source to detector plane, mm (None for a parallel beam).
    pub sid_mm: Option<f64>,
    /// Radiation Machine SAD: source to isocentre, mm.
    pub sad_mm: Option<f64>,
    /// Gantry Angle, IEC 61217 degrees in [0, 360) (None where the beam is not in an axial
    /// plane with the detector's top towards the head).
    pub gantry_angle_deg: Option<f64>,
    /// Isocenter Position, patient (LPS) mm.
    pub isocenter_mm: Option<Vec3>,
    /// Image Plane Pixel Spacing (row spacing, column spacing) at the detector, mm.
    pub pixel_spacing_mm: [f64; 2],
    /// RT Image Position: (x, y) of the first pixel's centre in the receptor frame, mm.
    pub image_position_mm: [f64; 2],
    /// Patient Orientation: the patient directions of a row and of a column (`L`, `F`, ...).
    pub patient_orientation: [String; 2],
}

impl RtImageGeometry {
    /// The tags of `view`, with its cone-beam parameters where it has them (SAD, gantry angle,
    /// isocentre).
    pub fn of_view(view: &Projection, cone: Option<&ConeBeam>) -> RtImageGeometry {
        let (a, b) = (view.col_step_in_world, view.row_step_in_world);
        let pitch = [norm(b), norm(a)];
        // Where the central ray (from the source, along the detector normal) meets the
        // detector: the receptor frame's origin.
        let principal = match view.source {
            Source::Point(s) => view.project(sub(s, view.normal())),
            Source::Direction(d) => view.project(sub(view.pixel00_in_world, scale(d, 1.0))),
        };
        let (r0, c0) = match (view.source, cone) {
            // Parallel beams have no point where "the" central ray lands: the isocentre's.
            (Source::Direction(_), Some(c)) => view.project(c.isocenter_mm),
            _ => principal,
        }
        .unwrap_or((
            (view.rows as f64 - 1.0) / 2.0,
            (view.cols as f64 - 1.0) / 2.0,
        ));
        let sid_mm = match view.source {
            Source::Point(s) => Some(dot(sub(s, view.pixel00_in_world), view.normal())),
            Source::Direction(_) => None,
        };
        let gantry_angle_deg = cone.and_then(|c| {
            let up = normalize(c.vup);
            (c.nrm.is_none() && (up[2] - 1.0).abs() < 1e-9)
                .then(|| (90.0 - c.gantry_angle_deg).rem_euclid(360.0))
        });
        RtImageGeometry {
            sid_mm,
            sad_mm: cone.filter(|c| !c.parallel).map(|c| c.sad_mm),
            gantry_angle_deg,
            isocenter_mm: cone.map(|c| c.isocenter_mm),
            pixel_spacing_mm: pitch,
            image_position_mm: [-c0 * pitch[1], r0 * pitch[0]],
            patient_orientation: [orientation(a), orientation(b)],
        }
    }
}

/// The DICOM patient-orientation letters of direction `v` (LPS): its main component first,
/// then any other of more than a fifth of its length.
fn orientation(v: Vec3) -> String {
    let n = normalize(v);
    let mut axes: Vec<usize> = (0..3).filter(|&k| n[k].abs() > 0.2).collect();
    axes.sort_by(|&i, &j| n[j].abs().total_cmp(&n[i].abs()));
    axes.iter()
        .map(|&k| match (k, n[k] > 0.0) {
            (0, true) => 'L',
            (0, false) => 'R',
            (1, true) => 'P',
            (1, false) => 'A',
            (2, true) => 'H',
            _ => 'F',
        })
        .collect()
}

/// Study and series UIDs shared by the views of one render.
#[derive(Clone, Debug)]
pub struct Series {
    pub study_uid: String,
    pub series_uid: String,
}

impl Series {
    pub fn new() -> Series {
        Series {
            study_uid: new_uid(),
            series_uid: new_uid(),
        }
    }
}

impl Default for Series {
    fn default() -> Self {
        Series::new()
    }
}

/// A fresh UID under the 2.25 root (a 128-bit number, as DICOM PS3.5 B.2 allows), from the
/// clock, the process and a randomly keyed hash.
pub fn new_uid() -> String {
    use std::hash::{BuildHasher, Hasher};
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNT: AtomicU64 = AtomicU64::new(0);
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let half = |salt: u64| {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u128(now);
        h.write_u32(std::process::id());
        h.write_u64(COUNT.fetch_add(1, Ordering::Relaxed));
        h.write_u64(salt);
        h.finish()
    };
    let n = ((half(1) as u128) << 64) | half(2) as u128;
    format!("2.25.{n}")
}

/// A decimal string (DS) value of at most 16 characters, as DICOM requires: the shortest fixed
/// form within 1e-12 of the value (`1000`, `-295.3125`: float noise is dropped), else the
/// shortest such exponent form, else the closest that fits.
fn ds_value(v: f64) -> String {
    let v = if v == 0.0 { 0.0 } else { v }; // no "-0"
    let trim = |s: String| {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    };
    let err = |s: &String| (s.parse::<f64>().unwrap_or(f64::INFINITY) - v).abs();
    let close = |s: &String| err(s) <= 1e-12 * v.abs();
    let fits = |s: &String| s.len() <= 16;
    let fixed: Vec<String> = (0..=15)
        .map(|p| trim(format!("{v:.p$}")))
        .filter(fits)
        .collect();
    let exponent: Vec<String> = (0..=12).map(|p| format!("{v:.p$e}")).filter(fits).collect();
    let shortest_close = |c: &[String]| {
        c.iter()
            .filter(|s| close(s))
            .min_by_key(|s| s.len())
            .cloned()
    };
    shortest_close(&fixed)
        .or_else(|| shortest_close(&exponent))
        .or_else(|| {
            fixed
                .iter()
                .chain(&exponent)
                .min_by(|a, b| err(a).total_cmp(&err(b)).then(a.len().cmp(&b.len())))
                .cloned()
        })
        .unwrap_or_else(|| format!("{v:.6e}"))
}

fn ds(values: &[f64]) -> PrimitiveValue {
    PrimitiveValue::Strs(values.iter().map(|&v| ds_value(v)).collect())
}

/// The rescale that maps 16-bit stored values onto the image's range: (slope, intercept), as
/// the DS strings state them (so decoding them gives what encoding used).
pub fn rescale_of(image: &Image) -> (f64, f64) {
    let (lo, hi) = (image.min() as f64, image.max() as f64);
    let slope = if hi > lo { (hi - lo) / 65535.0 } else { 1.0 };
    let parse = |v: f64| ds_value(v).parse::<f64>().unwrap_or(v);
    (parse(slope), parse(lo))
}

/// One RT Image: the image's pixels, `window` (rendered units) as the display window, `geometry`
/// in the tags, view `index` of a render whose UIDs are `series`.
pub fn encode_rt_image(
    image: &Image,
    window: (f32, f32),
    geometry: &RtImageGeometry,
    series: &Series,
    index: usize,
) -> Result<Vec<u8>, String> {
    let rows = u16::try_from(image.rows).map_err(|_| "DICOM images have at most 65535 rows")?;
    let cols = u16::try_from(image.cols).map_err(|_| "DICOM images have at most 65535 columns")?;
    let (slope, intercept) = rescale_of(image);
    let pixels: Vec<u16> = image
        .data
        .iter()
        .map(|&v| ((v as f64 - intercept) / slope).round().clamp(0.0, 65535.0) as u16)
        .collect();
    let mut o = InMemDicomObject::new_empty();
    let mut put = |tag: Tag, vr: VR, value: PrimitiveValue| {
        o.put(DataElement::new(tag, vr, value));
    };
    let s = |v: &str| PrimitiveValue::from(v.to_string());
    let empty = PrimitiveValue::Empty;
    let sop_uid = new_uid();
    let now = chrono_now();

    // SOP Common, Patient and General Study (type 2 elements present, empty).
    put(tags::SOP_CLASS_UID, VR::UI, s(uids::RT_IMAGE_STORAGE));
    put(tags::SOP_INSTANCE_UID, VR::UI, s(&sop_uid));
    put(
        tags::IMAGE_TYPE,
        VR::CS,
        PrimitiveValue::Strs(
            ["DERIVED", "SECONDARY", "DRR"]
                .map(String::from)
                .to_vec()
                .into(),
        ),
    );
    put(tags::STUDY_DATE, VR::DA, s(&now.0));
    put(tags::CONTENT_DATE, VR::DA, s(&now.0));
    put(tags::STUDY_TIME, VR::TM, s(&now.1));
    put(tags::CONTENT_TIME, VR::TM, s(&now.1));
    put(tags::ACCESSION_NUMBER, VR::SH, empty.clone());
    put(tags::MODALITY, VR::CS, s("RTIMAGE"));
    // A digitally reconstructed radiograph is made on a workstation.
    put(tags::CONVERSION_TYPE, VR::CS, s("WSD"));
    put(tags::MANUFACTURER, VR::LO, s("drr"));
    put(tags::REFERRING_PHYSICIAN_NAME, VR::PN, empty.clone());
    put(tags::MANUFACTURER_MODEL_NAME, VR::LO, s("drr"));
    put(tags::PATIENT_NAME, VR::PN, empty.clone());
    put(tags::PATIENT_ID, VR::LO, empty.clone());
    put(tags::PATIENT_BIRTH_DATE, VR::DA, empty.clone());
    put(tags::PATIENT_SEX, VR::CS, empty.clone());
    put(
        tags::SOFTWARE_VERSIONS,
        VR::LO,
        s(concat!("drr ", env!("CARGO_PKG_VERSION"))),
    );
    put(tags::STUDY_INSTANCE_UID, VR::UI, s(&series.study_uid));
    put(tags::SERIES_INSTANCE_UID, VR::UI, s(&series.series_uid));
    put(tags::STUDY_ID, VR::SH, empty.clone());
    put(tags::SERIES_NUMBER, VR::IS, s("1"));
    put(tags::INSTANCE_NUMBER, VR::IS, s(&(index + 1).to_string()));
    put(
        tags::PATIENT_ORIENTATION,
        VR::CS,
        PrimitiveValue::Strs(geometry.patient_orientation.to_vec().into()),
    );

    // Image Pixel and Modality LUT (rescale) / VOI LUT (window).
    put(tags::SAMPLES_PER_PIXEL, VR::US, PrimitiveValue::from(1u16));
    put(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, s("MONOCHROME2"));
    put(tags::ROWS, VR::US, PrimitiveValue::from(rows));
    put(tags::COLUMNS, VR::US, PrimitiveValue::from(cols));
    put(tags::BITS_ALLOCATED, VR::US, PrimitiveValue::from(16u16));
    put(tags::BITS_STORED, VR::US, PrimitiveValue::from(16u16));
    put(tags::HIGH_BIT, VR::US, PrimitiveValue::from(15u16));
    put(
        tags::PIXEL_REPRESENTATION,
        VR::US,
        PrimitiveValue::from(0u16),
    );
    put(tags::RESCALE_INTERCEPT, VR::DS, ds(&[intercept]));
    put(tags::RESCALE_SLOPE, VR::DS, ds(&[slope]));
    put(tags::RESCALE_TYPE, VR::LO, s("US"));
    let (lo, hi) = (window.0 as f64, window.1 as f64);
    put(tags::WINDOW_CENTER, VR::DS, ds(&[(lo + hi) / 2.0]));
    put(tags::WINDOW_WIDTH, VR::DS, ds(&[(hi - lo).max(slope)]));

    // RT Image.
    put(tags::RT_IMAGE_LABEL, VR::SH, s(&format!("DRR {index}")));
    put(
        tags::RT_IMAGE_DESCRIPTION,
        VR::ST,
        s(&format!("drr {:?}", image.kind)),
    );
    put(tags::RT_IMAGE_PLANE, VR::CS, s("NORMAL"));
    put(
        tags::IMAGE_PLANE_PIXEL_SPACING,
        VR::DS,
        ds(&geometry.pixel_spacing_mm),
    );
    put(
        tags::RT_IMAGE_POSITION,
        VR::DS,
        ds(&geometry.image_position_mm),
    );
    put(tags::X_RAY_IMAGE_RECEPTOR_ANGLE, VR::DS, ds(&[0.0]));
    if let (Some(sad), Some(sid)) = (geometry.sad_mm, geometry.sid_mm) {
        // The receptor's origin from the isocentre along the beam axis (towards the source).
        put(
            tags::X_RAY_IMAGE_RECEPTOR_TRANSLATION,
            VR::DS,
            ds(&[0.0, 0.0, sad - sid]),
        );
    }
    put(tags::RADIATION_MACHINE_NAME, VR::SH, s("drr"));
    if let Some(sad) = geometry.sad_mm {
        put(tags::RADIATION_MACHINE_SAD, VR::DS, ds(&[sad]));
    }
    put(
        tags::RT_IMAGE_SID,
        VR::DS,
        geometry.sid_mm.map_or(empty.clone(), |v| ds(&[v])),
    );
    if let Some(a) = geometry.gantry_angle_deg {
        put(tags::GANTRY_ANGLE, VR::DS, ds(&[a]));
        put(tags::BEAM_LIMITING_DEVICE_ANGLE, VR::DS, ds(&[0.0]));
        put(tags::PATIENT_SUPPORT_ANGLE, VR::DS, ds(&[0.0]));
    }
    if let Some(iso) = geometry.isocenter_mm {
        put(tags::ISOCENTER_POSITION, VR::DS, ds(&iso));
    }
    put(tags::PIXEL_DATA, VR::OW, PrimitiveValue::U16(pixels.into()));

    let file = o
        .with_meta(FileMetaTableBuilder::new().transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN))
        .map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    file.write_all(&mut out).map_err(|e| e.to_string())?;
    Ok(out)
}

/// Today's date and the time (UTC) as DICOM DA and TM strings.
fn chrono_now() -> (String, String) {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let days = (secs / 86_400) as i64;
    let t = secs % 86_400;
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    (
        format!("{y:04}{m:02}{d:02}"),
        format!("{:02}{:02}{:02}", t / 3600, (t / 60) % 60, t % 60),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimal_strings_fit_sixteen_characters_and_round_trip_closely() {
        for v in [
            0.0,
            -0.0,
            1.0,
            1500.0,
            -175.25,
            1.0241234567891e-4,
            123456.789012345,
            -1.2345678901e-9,
            6.02e23,
        ] {
            let s = ds_value(v);
            assert!(s.len() <= 16, "{s}");
            let back: f64 = s.parse().unwrap();
            assert!(
                (back - v).abs() <= 1e-10 * v.abs().max(1e-300),
                "{v} -> {s}"
            );
        }
        assert_eq!(ds_value(-0.0), "0");
        // Plain numbers stay plain; float noise below 1e-12 goes.
        assert_eq!(ds_value(1000.0), "1000");
        assert_eq!(ds_value(-295.312_500_000_01), "-295.3125");
        assert_eq!(ds_value(6.02e23), "6.02e23");
    }

    #[test]
    fn the_civil_date_is_right() {
        let (d, t) = chrono_now();
        assert_eq!((d.len(), t.len()), (8, 6));
        assert!(d.starts_with("20"), "{d}");
    }

    #[test]
    fn orientation_letters_follow_lps() {
        assert_eq!(orientation([1.0, 0.0, 0.0]), "L");
        assert_eq!(orientation([0.0, 0.0, -2.0]), "F");
        assert_eq!(orientation([-0.8, 0.6, 0.0]), "RP");
    }

    #[test]
    fn the_default_view_has_plastimatch_geometry_in_iec_terms() {
        // plastimatch gantry 90: the source anterior, IEC gantry 0.
        let cone = ConeBeam {
            gantry_angle_deg: 90.0,
            ..ConeBeam::default()
        };
        let g = RtImageGeometry::of_view(&cone.projection(), Some(&cone));
        assert!((g.gantry_angle_deg.unwrap() - 0.0).abs() < 1e-9);
        assert!((g.sid_mm.unwrap() - 1500.0).abs() < 1e-9);
        assert_eq!(g.sad_mm, Some(1000.0));
        // 512 pixels of 600/512 mm about the centre: the first at (-299.41, +299.41).
        let half = 600.0 / 2.0 - 600.0 / 1024.0;
        assert!((g.image_position_mm[0] + half).abs() < 1e-9, "{g:?}");
        assert!((g.image_position_mm[1] - half).abs() < 1e-9, "{g:?}");
        // Source anterior, looking posterior: a row runs to the patient's left, a column down.
        assert_eq!(g.patient_orientation, ["L".to_string(), "F".to_string()]);
    }
}
