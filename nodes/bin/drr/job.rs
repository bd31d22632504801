//! What a render does, resolved from the flags or a scene file: the volume, the mask, the
//! views, the pose and the options, and the graph they apply to.

use std::path::PathBuf;

use drr::{ConeBeam, DrrError, phantom};

use crate::args::{Algorithm, GeometryArgs, HuArg, RenderArgs};
use crate::errors::for_flags;
use crate::usage;

/// Everything `render` needs, resolved from the scene file or the flags (the volume is read
/// by [`Job::load`]).
pub struct Job {
    pub source: VolumeSource,
    /// Mask file, labels, and the value that voxels outside the labels become.
    pub mask: Option<(PathBuf, Vec<i64>, f32)>,
    pub views: Vec<drr::Projection>,
    pub pose: drr::geometry::Pose,
    pub options: drr::scene::RenderOptions,
}

pub enum VolumeSource {
    Phantom([usize; 3]),
    File(PathBuf),
}

impl Job {
    /// Reads the volume (and applies the mask): all of it, or with a region as much of it as
    /// the format allows reading on its own (see `drr::io::read_volume_region`); with a
    /// description for the summary.
    pub fn load(
        &self,
        region: Option<&drr::io::Region>,
        bar: &dyn drr::io::Progress,
    ) -> Result<(drr::io::PartRead, String), DrrError> {
        let read = |path: &std::path::Path| -> Result<drr::io::PartRead, DrrError> {
            let r = match region {
                None => drr::io::read_volume(path, bar).map(|volume| drr::io::PartRead {
                    volume,
                    whole: true,
                }),
                Some(r) => drr::io::read_volume_region(path, bar, r),
            };
            Ok(r?)
        };
        let (mut part, desc) = match &self.source {
            VolumeSource::Phantom(dims) => (
                drr::io::PartRead {
                    volume: phantom::thorax(*dims),
                    whole: true,
                },
                format!("{}x{}x{} phantom", dims[0], dims[1], dims[2]),
            ),
            VolumeSource::File(path) => {
                let p = read(path)?;
                let d = p.volume.dims;
                let desc = format!("{}x{}x{} volume {}", d[0], d[1], d[2], path.display());
                (p, desc)
            }
        };
        if let Some((path, labels, air)) = &self.mask {
            let m = read(path)?;
            part.whole &= m.whole;
            part.volume = drr::scene::apply_mask(&part.volume, &m.volume, labels, *air)?;
        }
        Ok((part, desc))
    }
}

pub fn resolve(args: &RenderArgs) -> Result<Job, DrrError> {
    let scene = args
        .scene
        .as_deref()
        .map(drr::scene::SceneFile::load)
        .transpose()?;
    let p = &args.physics;
    // Physics: flags win over the scene file.
    let mu_water = p.mu_water.unwrap_or(drr::scene::MU_WATER_PER_MM);
    let hu = match p.hu_conversion {
        Some(HuArg::Linear) => Some(drr::scene::HuConversion::Linear {
            mu_water_per_mm: mu_water,
        }),
        Some(HuArg::None) => Some(drr::scene::HuConversion::None),
        None if p.mu_water.is_some() => Some(drr::scene::HuConversion::Linear {
            mu_water_per_mm: mu_water,
        }),
        None => scene.as_ref().and_then(|s| s.hu_conversion),
    };
    if p.mu_water.is_some() && matches!(hu, Some(drr::scene::HuConversion::None)) {
        return Err(usage(
            "--mu-water applies to --hu-conversion linear, not none",
        ));
    }
    let options = drr::scene::RenderOptions {
        model: p.algorithm.map(|a| match a {
            Algorithm::Exact => drr::brick::Model::Exact,
            Algorithm::Trilinear => drr::brick::Model::Trilinear,
            Algorithm::Nearest => drr::brick::Model::Nearest,
        }),
        step_voxels: p.step,
        hu_conversion: hu,
        exponential: p.exponential || scene.as_ref().is_some_and(|s| s.exponential),
    };

    let source = match (&scene, &args.input) {
        (Some(s), _) => match &s.volume {
            drr::scene::VolumeSource::Phantom { dims } => VolumeSource::Phantom(*dims),
            drr::scene::VolumeSource::File(path) => VolumeSource::File(path.clone()),
        },
        (None, Some(path)) => VolumeSource::File(path.clone()),
        (None, None) => VolumeSource::Phantom(args.phantom.unwrap_or([256, 256, 160])),
    };
    let air = hu
        .unwrap_or(drr::scene::HuConversion::Linear {
            mu_water_per_mm: mu_water,
        })
        .air_value();
    let mask = match (&scene, &p.mask, &p.labels) {
        (_, Some(path), Some(labels)) => Some((path.clone(), labels.0.clone(), air)),
        (Some(s), None, None) => s
            .mask
            .as_ref()
            .map(|m| (m.path.clone(), m.labels.clone(), air)),
        _ => None,
    };

    let (views, pose) = match &scene {
        Some(s) => (
            s.views
                .iter()
                .map(|v| v.projection())
                .collect::<Result<Vec<_>, _>>()?,
            s.pose.unwrap_or_default(),
        ),
        None => {
            let g = &args.geometry;
            let base = cone_beam(g)?;
            let n = if g.nrm.is_some() {
                1
            } else {
                g.num_angles.unwrap_or(1)
            };
            if g.nrm.is_some() && g.num_angles.is_some_and(|n| n > 1) {
                eprintln!(
                    "note: --nrm fixes the view, so --num-angles gives one image (as in plastimatch)"
                );
            }
            let spacing = g.gantry_angle_spacing.unwrap_or(360.0 / n as f64);
            let views = (0..n)
                .map(|i| {
                    ConeBeam {
                        gantry_angle_deg: base.gantry_angle_deg + i as f64 * spacing,
                        ..base.clone()
                    }
                    .projection()
                })
                .collect();
            let pose = g
                .pose
                .map_or_else(drr::geometry::Pose::default, |v| drr::geometry::Pose {
                    rotation_deg: [v[0], v[1], v[2]],
                    translation_mm: [v[3], v[4], v[5]],
                    centre_mm: None,
                });
            (views, pose)
        }
    };
    Ok(Job {
        source,
        mask,
        views,
        pose,
        options,
    })
}

/// The graph to render: the file's or the built-in one, with the flags' options applied.
pub fn job_graph(
    args: &RenderArgs,
    job: &Job,
    notes: &mut Vec<String>,
) -> Result<drr::DrrGraph, DrrError> {
    let mut graph = match &args.graph {
        Some(path) => drr::load_graph(path)?,
        None => drr::parse_graph("graphs/default.ron", drr::DEFAULT_GRAPH)?,
    };
    // The options come from the flags (and the scene's physics): name the flags.
    notes.extend(drr::scene::apply_options(&mut graph, &job.options).map_err(for_flags)?);
    let physics = args.xray.options();
    if !physics.is_empty() {
        graph = drr::physics::apply_physics(&graph, &physics)?;
    }
    Ok(graph)
}

/// The first view the geometry flags describe (with plastimatch's defaults), checked.
pub fn cone_beam(g: &GeometryArgs) -> Result<ConeBeam, DrrError> {
    let base = ConeBeam {
        sad_mm: g.sad.unwrap_or(1000.0),
        sid_mm: g.sid.unwrap_or(1500.0),
        dim: g.dim.unwrap_or([512, 512]),
        detector_size_mm: g.detector_size.unwrap_or([600.0, 600.0]),
        image_center_px: g.image_center,
        isocenter_mm: g.isocenter.unwrap_or([0.0; 3]),
        gantry_angle_deg: g.gantry_angle.unwrap_or(0.0),
        nrm: g.nrm,
        vup: g.vup.unwrap_or([0.0, 0.0, 1.0]),
        parallel: g.parallel,
    };
    base.validate().map_err(|e| for_flags(e.into()))?;
    Ok(base)
}

pub fn max_detector(job: &Job) -> [usize; 2] {
    [
        job.views.iter().map(|v| v.rows).max().unwrap_or(1),
        job.views.iter().map(|v| v.cols).max().unwrap_or(1),
    ]
}
