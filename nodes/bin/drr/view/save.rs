//! The page's save buttons: the image a tab shows (PNG through the page's window, or NPY
//! floats, encoded by `drr::output`) and the scene file (RON, as `drr render --scene` reads
//! it) that reproduces it. Files go into `--save-dir` as `drr-view-NNNN.ext`, each written
//! atomically; the page never names a path.

use std::path::{Path, PathBuf};

use drr::DrrError;
use drr::output;
use drr::scene::{MaskSpec, SCENE_VERSION, SceneFile, ViewSpec, VolumeSource};

use super::Subject;
use super::protocol::ImageFormat;
use super::session::{Save, Shown};

/// Writes what `save` asks for; returns the path and what was written.
pub fn save(subject: &Subject, save: &Save, shown: &Shown) -> Result<(PathBuf, String), DrrError> {
    let image = &shown.image;
    let (ext, bytes, what) = match save {
        Save::Image {
            format: ImageFormat::Png,
            window,
        } => {
            let window = window.map_or((image.min(), image.max()), |[lo, hi]| {
                (lo as f32, hi as f32)
            });
            let (bytes, (lo, hi)) = output::encode_png16_window(image, window).map_err(|e| {
                output::OutputError::Encode {
                    path: subject.save_dir.clone(),
                    format: "PNG",
                    source: Box::new(e),
                }
            })?;
            let what = format!(
                "{} x {} 16-bit PNG, window [{lo}, {hi}]",
                image.rows, image.cols
            );
            ("png", bytes, what)
        }
        Save::Image {
            format: ImageFormat::Npy,
            ..
        } => {
            let bytes = output::encode_npy(&[image.rows, image.cols], image.data.iter().copied());
            let what = format!("{} x {} float32 NPY", image.rows, image.cols);
            ("npy", bytes, what)
        }
        Save::Scene => {
            let text = scene_text(subject, shown)?;
            ("ron", text.into_bytes(), "scene file".to_string())
        }
    };
    let path = next_free(&subject.save_dir, ext);
    output::write_atomic(&path, &bytes)?;
    Ok((path, what))
}

/// `drr-view-0001.ext`: the first number not yet taken by a file with that extension.
fn next_free(dir: &Path, ext: &str) -> PathBuf {
    let taken = |n: u32, e: &str| dir.join(format!("drr-view-{n:04}.{e}")).exists();
    let mut n = 1;
    while taken(n, ext) {
        n += 1;
    }
    dir.join(format!("drr-view-{n:04}.{ext}"))
}

/// An absolute path, so the scene file works from wherever it is saved (relative paths in a
/// scene file are read against the file's folder).
fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

/// The RON scene file of what `shown` shows, with a comment giving the command that renders
/// it again (the ray model and step are the graph's, not the scene's).
pub fn scene_text(subject: &Subject, shown: &Shown) -> Result<String, DrrError> {
    let job = &subject.job;
    let volume = match &job.source {
        crate::job::VolumeSource::Phantom(dims) => VolumeSource::Phantom { dims: *dims },
        crate::job::VolumeSource::File(path) => VolumeSource::File(absolute(path)),
    };
    let mask = job.mask.as_ref().map(|(path, labels, _)| MaskSpec {
        path: absolute(path),
        labels: labels.clone(),
    });
    let scene = SceneFile {
        version: SCENE_VERSION,
        volume,
        hu_conversion: job.options.hu_conversion,
        mask,
        label_materials: None,
        pose: Some(shown.pose),
        exponential: shown.state.exponential,
        views: vec![ViewSpec::ConeBeam(shown.cone.clone())],
    };
    let body = scene_ron(&scene)?;
    let s = &shown.state;
    let graph = subject
        .args
        .graph
        .as_ref()
        .map_or(String::new(), |g| format!("{} ", absolute(g).display()));
    Ok(format!(
        "// Saved by drr view: {}, gantry {:.2} deg, tilt {:.2} deg, zoom {:.3}.\n\
         // Render it again with\n\
         //   drr render {graph}--scene THIS_FILE --algorithm {} --step {} -o image.png\n\
         {body}\n",
        subject.volume_desc,
        s.gantry_deg,
        s.tilt_deg,
        s.zoom,
        format!("{:?}", s.model).to_lowercase(),
        s.step_voxels,
    ))
}

/// RON as scene files are read (`Some` and newtype variants implicit, as a person writes
/// them: `pose: (rotation_deg: ...)`, `ConeBeam(sad_mm: ...)`).
fn scene_ron(scene: &SceneFile) -> Result<String, DrrError> {
    drr::engine::graph::ron_options()
        .to_string_pretty(scene, ron::ser::PrettyConfig::default())
        .map_err(|e| {
            DrrError::from(drr::output::OutputError::Encode {
                path: "scene.ron".into(),
                format: "scene RON",
                source: Box::new(e),
            })
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use drr::geometry::{ConeBeam, Pose};
    use drr::scene::HuConversion;

    #[test]
    fn scene_files_read_back_as_written() {
        let scene = SceneFile {
            version: SCENE_VERSION,
            volume: VolumeSource::File("/data/ct.nii.gz".into()),
            hu_conversion: Some(HuConversion::Linear {
                mu_water_per_mm: 0.02,
            }),
            mask: Some(MaskSpec {
                path: "/data/labels.nii.gz".into(),
                labels: vec![1, 3],
            }),
            label_materials: None,
            pose: Some(Pose {
                rotation_deg: [1.0, -2.0, 3.5],
                translation_mm: [0.0, 10.0, -4.0],
                centre_mm: Some([1.0, 2.0, 3.0]),
            }),
            exponential: true,
            views: vec![ViewSpec::ConeBeam(ConeBeam {
                nrm: Some([0.5, -0.5, 0.7]),
                image_center_px: Some([10.0, 20.5]),
                vup: [0.1, 0.2, 0.9],
                ..ConeBeam::default()
            })],
        };
        let text = scene_ron(&scene).unwrap();
        let back = SceneFile::parse("saved.ron", &text).unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(back, scene, "{text}");
        assert!(!text.contains("Some("), "{text}");
        // `None`, the variant, is not `None`, the absent option.
        let none = SceneFile {
            hu_conversion: Some(HuConversion::None),
            ..scene
        };
        let text = scene_ron(&none).unwrap();
        let back = SceneFile::parse("saved.ron", &text).unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(back, none, "{text}");
    }
}
