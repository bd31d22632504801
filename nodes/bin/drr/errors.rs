//! The library names fields (`sad_mm`); a value the user gave as a flag is reported by the
//! flag (`--sad`). This table is the one place that knows which flag sets which field.

use drr::DrrError;

/// (field as the library names it, the flag that sets it).
const FLAGS: &[(&str, &str)] = &[
    ("sad_mm", "--sad"),
    ("sid_mm", "--sid"),
    ("dim", "--dim"),
    ("detector_size_mm[0]", "--detector-size rows"),
    ("detector_size_mm[1]", "--detector-size cols"),
    ("image_center_px", "--image-center"),
    ("isocenter_mm", "--isocenter"),
    ("gantry_angle_deg", "--gantry-angle"),
    ("nrm", "--nrm"),
    ("vup", "--vup"),
    ("step_voxels", "--step"),
    ("hu_conversion", "--hu-conversion"),
    ("labels", "--labels"),
    ("mask", "--mask"),
    ("devices", "--devices"),
    ("label_volume", "--label-volume"),
    ("label_materials", "--label-materials"),
    ("scatter_sigma", "--scatter-sigma"),
    ("scatter_sigma_mm", "--scatter-sigma-mm"),
];

/// The flag that sets `field`, if one does.
pub fn flag_of(field: &str) -> Option<&'static str> {
    FLAGS
        .iter()
        .find(|(f, _)| *f == field)
        .map(|(_, flag)| *flag)
}

/// `e` as the user who gave the value by a flag reads it: a field with a flag becomes a
/// [`DrrError::Usage`] naming the flag (the library's error kept as its cause); anything else
/// is returned as it is.
pub fn for_flags(e: DrrError) -> DrrError {
    match e.field().and_then(flag_of) {
        Some(flag) => DrrError::Usage {
            message: e.message_as(flag),
            cause: Some(Box::new(e)),
        },
        None => e,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_become_flags() {
        let view = drr::ConeBeam {
            sad_mm: -1.0,
            ..Default::default()
        };
        let e = for_flags(view.validate().unwrap_err().into());
        assert_eq!(e.to_string(), "--sad -1 must be positive and finite");
        assert!(e.is_bad_input());
        let DrrError::Usage { cause: Some(c), .. } = &e else {
            panic!("{e:?}")
        };
        assert_eq!(c.field(), Some("sad_mm"));
        let view = drr::ConeBeam {
            detector_size_mm: [300.0, 0.0],
            ..Default::default()
        };
        let e = for_flags(view.validate().unwrap_err().into());
        assert_eq!(
            e.to_string(),
            "--detector-size cols 0 must be positive and finite"
        );
        // Every field the library's ConeBeam checks has a flag.
        for field in [
            "sad_mm",
            "sid_mm",
            "dim",
            "image_center_px",
            "isocenter_mm",
            "gantry_angle_deg",
            "nrm",
            "vup",
        ] {
            assert!(flag_of(field).is_some(), "{field}");
        }
    }
}
