//! DICOM fixtures, built through dicom-object's in-memory API. Also a module of
//! tests/fuzz_inputs.rs (`#[path]`).

use std::path::{Path, PathBuf};

use dicom_core::value::{DataSetSequence, PrimitiveValue};
use dicom_core::{DataElement, Length, Tag, VR};
use dicom_dictionary_std::tags;
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

/// A decimal string (DS) of one or more numbers.
pub fn ds(v: &[f64]) -> PrimitiveValue {
    PrimitiveValue::Strs(v.iter().map(|x| format!("{x}")).collect::<Vec<_>>().into())
}

/// Puts element `tag` of `vr` holding `value`.
pub fn put(o: &mut InMemDicomObject, tag: Tag, vr: VR, value: impl Into<PrimitiveValue>) {
    o.put(DataElement::new(tag, vr, value.into()));
}

/// Writes `obj` as a file with transfer syntax `ts`.
pub fn write(obj: InMemDicomObject, ts: &str, path: &Path) -> PathBuf {
    obj.with_meta(FileMetaTableBuilder::new().transfer_syntax(ts))
        .unwrap()
        .write_to_file(path)
        .unwrap();
    path.to_path_buf()
}

/// A sequence of one item holding `e`.
fn item(tag: Tag, e: DataElement<InMemDicomObject>) -> DataElement<InMemDicomObject> {
    DataElement::new(
        tag,
        VR::SQ,
        DataSetSequence::new(
            vec![InMemDicomObject::from_element_iter([e])],
            Length::UNDEFINED,
        ),
    )
}

/// Makes `o` an enhanced multi-frame image: its orientation and pixel spacing move into the
/// shared functional groups, and each frame gets a position and a rescale intercept (slope 1)
/// in the per-frame groups. The pixel data stays `o`'s.
pub fn make_enhanced(
    o: &mut InMemDicomObject,
    orientation: [f64; 6],
    spacing: [f64; 2],
    frames: &[([f64; 3], f64)],
) {
    for tag in [
        tags::IMAGE_POSITION_PATIENT,
        tags::IMAGE_ORIENTATION_PATIENT,
        tags::PIXEL_SPACING,
        tags::RESCALE_SLOPE,
        tags::RESCALE_INTERCEPT,
    ] {
        o.remove_element(tag);
    }
    let shared = InMemDicomObject::from_element_iter([
        item(
            tags::PLANE_ORIENTATION_SEQUENCE,
            DataElement::new(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, ds(&orientation)),
        ),
        item(
            tags::PIXEL_MEASURES_SEQUENCE,
            DataElement::new(tags::PIXEL_SPACING, VR::DS, ds(&spacing)),
        ),
    ]);
    o.put(DataElement::new(
        tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE,
        VR::SQ,
        DataSetSequence::new(vec![shared], Length::UNDEFINED),
    ));
    let frames: Vec<InMemDicomObject> = frames
        .iter()
        .map(|(position, intercept)| {
            let pos = item(
                tags::PLANE_POSITION_SEQUENCE,
                DataElement::new(tags::IMAGE_POSITION_PATIENT, VR::DS, ds(position)),
            );
            let mut tr = InMemDicomObject::new_empty();
            put(&mut tr, tags::RESCALE_SLOPE, VR::DS, ds(&[1.0]));
            put(&mut tr, tags::RESCALE_INTERCEPT, VR::DS, ds(&[*intercept]));
            let tr = DataElement::new(
                tags::PIXEL_VALUE_TRANSFORMATION_SEQUENCE,
                VR::SQ,
                DataSetSequence::new(vec![tr], Length::UNDEFINED),
            );
            InMemDicomObject::from_element_iter([pos, tr])
        })
        .collect();
    let n = frames.len();
    o.put(DataElement::new(
        tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
        VR::SQ,
        DataSetSequence::new(frames, Length::UNDEFINED),
    ));
    put(o, tags::NUMBER_OF_FRAMES, VR::IS, n.to_string());
}
