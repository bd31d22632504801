//! What a render does, resolved from the flags or a scene file: the volume, the mask, the
//! views, the pose and the options, and the graph they apply to; and the warnings about flags
//! that are ignored or contradict each other.

use std::path::PathBuf;

use drr::engine::{DeviceInfo, DeviceKind};
use drr::geometry::{Projection, Vec3};
use drr::volume::Grid;
use drr::{ConeBeam, DrrError, phantom};

use crate::args::{Algorithm, GeometryArgs, HuArg, Isocenter, RenderArgs};
use crate::errors::for_flags;
use crate::usage;

/// Everything `render` needs, resolved from the scene file or the flags (the volume is read
/// by [`Job::load`]).
pub struct Job {
    pub source: VolumeSource,
    /// Mask file, labels, and the value that voxels outside the labels become.
    pub mask: Option<(PathBuf, Vec<i64>, f32)>,
    /// Label volume and its materials (`--label-volume`): the volume is coded by its labels.
    pub labels: Option<LabelSource>,
    /// The views on the whole detector; with the isocentre at the volume's centre once
    /// [`Job::frame`] has seen the volume.
    pub views: Vec<JobView>,
    /// The isocentre is the volume's centre (`--isocenter center`, the flags' default): set by
    /// [`Job::frame`].
    pub isocenter_at_centre: bool,
    /// `--subwindow`: rows R1..=R2, columns C1..=C2 of every view.
    pub subwindow: Option<[usize; 4]>,
    pub pose: drr::geometry::Pose,
    pub options: drr::scene::RenderOptions,
    /// Flags that are ignored or contradict each other (`drr render --strict` refuses them).
    pub flag_warnings: Vec<String>,
}

/// One view: its projection, and the plastimatch parameters it came from when it has them
/// (for the DICOM tags and the isocentre).
#[derive(Clone, Debug)]
pub struct JobView {
    pub cone: Option<ConeBeam>,
    pub projection: Projection,
}

pub enum VolumeSource {
    Phantom([usize; 3]),
    File(PathBuf),
}

/// A label volume, what its labels are, and the density curve for labels without a density.
pub struct LabelSource {
    pub path: PathBuf,
    pub materials: drr::physics::LabelMaterials,
    pub density: drr::vocab::DensityCurve,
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
        if let Some(l) = &self.labels {
            let m = read(&l.path)?;
            part.whole &= m.whole;
            let points = l.density.model().kernel_points();
            part.volume =
                drr::physics::labels::code_labels(&part.volume, &m.volume, &l.materials, &points)
                    .map_err(|e| for_flags(e.into()))?;
        }
        Ok((part, desc))
    }

    /// Puts the isocentre of the flags' views at the centre of the volume on `grid` (when
    /// it is to be there).
    pub fn frame(&mut self, grid: &Grid) {
        if !self.isocenter_at_centre {
            return;
        }
        let centre = grid.centre_mm();
        for v in &mut self.views {
            if let Some(cone) = &mut v.cone {
                cone.isocenter_mm = centre;
                v.projection = cone.projection();
            }
        }
    }

    /// The views as rendered: the whole detector's, or their `--subwindow`.
    pub fn projections(&self) -> Vec<Projection> {
        self.views
            .iter()
            .map(|v| match self.subwindow {
                Some(w) => subwindow(&v.projection, w),
                None => v.projection,
            })
            .collect()
    }

    /// The views' cone-beam parameters as rendered (the subwindow's image centre and size),
    /// where the views have them.
    pub fn cones(&self) -> Vec<Option<ConeBeam>> {
        self.views
            .iter()
            .map(|v| {
                let mut c = v.cone.clone()?;
                if let Some([r1, r2, c1, c2]) = self.subwindow {
                    let [rows, cols] = c.dim;
                    let ic = c
                        .image_center_px
                        .unwrap_or([(rows as f64 - 1.0) / 2.0, (cols as f64 - 1.0) / 2.0]);
                    let pitch = [0, 1].map(|k| c.detector_size_mm[k] / c.dim[k] as f64);
                    c.dim = [r2 - r1 + 1, c2 - c1 + 1];
                    c.detector_size_mm = [0, 1].map(|k| pitch[k] * c.dim[k] as f64);
                    c.image_center_px = Some([ic[0] - r1 as f64, ic[1] - c1 as f64]);
                }
                Some(c)
            })
            .collect()
    }

    /// How the views frame the volume on `grid` (see `drr::framing`): warnings with the views
    /// they apply to, worded for the command line. With a subwindow, also whether it misses
    /// the volume's shadow.
    pub fn framing(&self, grid: &Grid) -> Vec<Framing> {
        use drr::framing::{ViewWarning, check_view};
        let pose = self.pose.world_from_volume(grid.centre_mm());
        let mut found: Vec<Framing> = Vec::new();
        let mut note = |view: usize, w: ViewWarning, hint: String| {
            let text = format!("{w}{hint}");
            match found.iter_mut().find(|f| f.text == text) {
                Some(f) => f.views.push(view),
                None => found.push(Framing {
                    serious: w.is_serious(),
                    text,
                    views: vec![view],
                }),
            }
        };
        for (i, v) in self.views.iter().enumerate() {
            for w in check_view(&v.projection, grid, &pose) {
                let hint = self.hint(&w, v, grid);
                note(i, w, hint);
            }
            if let Some(win) = self.subwindow {
                let sub = subwindow(&v.projection, win);
                for w in check_view(&sub, grid, &pose) {
                    if let ViewWarning::OffDetector { .. } = w {
                        note(i, w, " (in --subwindow)".into());
                    }
                }
            }
        }
        found
    }

    /// What the user can change, for a warning about view `v`.
    fn hint(&self, w: &drr::framing::ViewWarning, v: &JobView, grid: &Grid) -> String {
        use drr::framing::ViewWarning;
        let Some(cone) = &v.cone else {
            return String::new();
        };
        match w {
            ViewWarning::BeyondDetector { .. } | ViewWarning::DetectorCutsVolume { .. }
                if cone.sid_mm <= cone.sad_mm =>
            {
                format!(
                    "; --sid {} is not beyond --sad {}: the detector must lie past the isocentre",
                    cone.sid_mm, cone.sad_mm
                )
            }
            ViewWarning::OffDetector { .. }
            | ViewWarning::PartlyOnDetector { .. }
            | ViewWarning::BehindSource
            | ViewWarning::BeyondDetector { .. }
                if !self.isocenter_at_centre =>
            {
                let c = grid.centre_mm();
                let off = drr::geometry::norm(drr::geometry::sub(cone.isocenter_mm, c));
                format!(
                    "; the isocentre is {off:.0} mm from the volume's centre ({:.1} {:.1} {:.1}): \
                     --isocenter center puts it there",
                    c[0], c[1], c[2]
                )
            }
            _ => String::new(),
        }
    }
}

/// A framing warning and the views it applies to.
pub struct Framing {
    pub text: String,
    /// A wrong image, not a cropped one (refused under --strict).
    pub serious: bool,
    pub views: Vec<usize>,
}

impl Framing {
    /// "view 3: ..." or "views 0, 1, 4: ..." or "all 36 views: ...".
    pub fn line(&self, total: usize) -> String {
        let which = match self.views.as_slice() {
            [_] if total == 1 => String::new(),
            [v] => format!("view {v}: "),
            vs if vs.len() == total => format!("all {total} views: "),
            vs if vs.len() <= 6 => format!(
                "views {}: ",
                vs.iter()
                    .map(usize::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            vs => format!(
                "{} of {total} views ({}, ...): ",
                vs.len(),
                vs[..3]
                    .iter()
                    .map(usize::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        format!("{which}{}", self.text)
    }
}

/// Rows R1..=R2 and columns C1..=C2 of `p`'s detector: the same pixel centres, fewer of them.
pub fn subwindow(p: &Projection, [r1, r2, c1, c2]: [usize; 4]) -> Projection {
    Projection {
        rows: r2 - r1 + 1,
        cols: c2 - c1 + 1,
        pixel00_in_world: p.pixel_centre(r1 as f64, c1 as f64),
        ..*p
    }
}

pub fn resolve(args: &RenderArgs) -> Result<Job, DrrError> {
    let scene = args
        .volume
        .scene
        .as_deref()
        .map(drr::scene::SceneFile::load)
        .transpose()?;
    let p = &args.volume.physics;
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

    let source = match (&scene, &args.volume.input) {
        (Some(s), _) => match &s.volume {
            drr::scene::VolumeSource::Phantom { dims } => VolumeSource::Phantom(*dims),
            drr::scene::VolumeSource::File(path) => VolumeSource::File(path.clone()),
        },
        (None, Some(path)) => VolumeSource::File(path.clone()),
        (None, None) => VolumeSource::Phantom(args.volume.phantom.unwrap_or([256, 256, 160])),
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

    let (views, pose, isocenter_at_centre) = match &scene {
        Some(s) => {
            let views = s
                .views
                .iter()
                .map(|v| {
                    Ok(JobView {
                        cone: match v {
                            drr::scene::ViewSpec::ConeBeam(c) => Some(c.clone()),
                            _ => None,
                        },
                        projection: v.projection()?,
                    })
                })
                .collect::<Result<Vec<_>, DrrError>>()?;
            (views, s.pose.unwrap_or_default(), false)
        }
        None => {
            let g = &args.volume.geometry;
            let base = cone_beam(g)?;
            let n = if g.nrm.is_some() {
                1
            } else {
                g.num_angles.unwrap_or(1)
            };
            let spacing = g.gantry_angle_spacing.unwrap_or(360.0 / n as f64);
            let views = (0..n)
                .map(|i| {
                    let cone = ConeBeam {
                        gantry_angle_deg: base.gantry_angle_deg + i as f64 * spacing,
                        ..base.clone()
                    };
                    JobView {
                        projection: cone.projection(),
                        cone: Some(cone),
                    }
                })
                .collect();
            let pose = g
                .pose
                .map_or_else(drr::geometry::Pose::default, |v| drr::geometry::Pose {
                    rotation_deg: [v[0], v[1], v[2]],
                    translation_mm: [v[3], v[4], v[5]],
                    centre_mm: None,
                });
            let at_centre = !matches!(g.isocenter, Some(Isocenter::At(_)));
            (views, pose, at_centre)
        }
    };
    let subwindow = args.image.subwindow;
    if let Some([r1, r2, c1, c2]) = subwindow {
        for (i, v) in views.iter().enumerate() {
            let p = &v.projection;
            if r2 >= p.rows || c2 >= p.cols {
                return Err(usage(format!(
                    "--subwindow \"{r1} {r2} {c1} {c2}\": view {i}'s detector has rows 0..={} \
                     and columns 0..={}",
                    p.rows - 1,
                    p.cols - 1
                )));
            }
        }
    }
    let x = &args.xray;
    let density = match x.density {
        Some(crate::physics::DensityArg::Linear) => drr::vocab::DensityCurve::Linear,
        _ => drr::vocab::DensityCurve::Schneider,
    };
    // The flags' label volume, else the scene's.
    let labels = match (&x.label_volume, &x.label_materials, &scene) {
        (Some(path), Some(materials), _) => Some(LabelSource {
            path: path.clone(),
            materials: materials.clone(),
            density,
        }),
        (None, _, Some(s)) => match &s.label_materials {
            Some(l) => {
                if x.spectrum.is_none() {
                    return Err(usage(
                        "the scene's label_materials need --spectrum (materials are a \
                         polychromatic render's)",
                    ));
                }
                if x.materials.is_some() {
                    return Err(usage(
                        "--materials sets HU bounds; the scene's label_materials set the \
                         materials from labels: give one",
                    ));
                }
                Some(LabelSource {
                    path: l.path.clone(),
                    materials: l.materials()?,
                    density,
                })
            }
            None => None,
        },
        _ => None,
    };
    Ok(Job {
        source,
        mask,
        labels,
        views,
        isocenter_at_centre,
        subwindow,
        pose,
        options,
        flag_warnings: flag_warnings(args),
    })
}

/// Flags that are ignored or contradict each other, worded for the user.
fn flag_warnings(args: &RenderArgs) -> Vec<String> {
    let g = &args.volume.geometry;
    let p = &args.volume.physics;
    let im = &args.image;
    let mut w = Vec::new();
    if let (Some(Algorithm::Exact), Some(step)) = (p.algorithm, p.step) {
        w.push(format!(
            "--step {step} is ignored: --algorithm exact follows each ray through every voxel \
             it crosses, with no step"
        ));
    }
    if g.nrm.is_some() {
        if let Some(n) = g.num_angles.filter(|&n| n > 1) {
            w.push(format!(
                "--num-angles {n} is ignored: --nrm fixes the view, so there is one image (as in \
                 plastimatch)"
            ));
        }
        if let Some(a) = g.gantry_angle {
            w.push(format!(
                "--gantry-angle {a} is ignored: --nrm sets the direction to the source (as in \
                 plastimatch)"
            ));
        }
        if g.gantry_angle_spacing.is_some() {
            w.push("--gantry-angle-spacing is ignored: --nrm gives one view".into());
        }
    } else if g.gantry_angle_spacing.is_some() && g.num_angles.unwrap_or(1) == 1 {
        w.push("--gantry-angle-spacing is ignored: there is one view (--num-angles 1)".into());
    }
    if let (true, Some(s)) = (im.autoscale, im.intensity_scale) {
        if s > 0.0 {
            w.push(format!(
                "--intensity-scale {s} is ignored: --autoscale maps each image onto its range \
                 whatever its scale"
            ));
        }
    }
    if im.geometry_only {
        let ignored: Vec<&str> = [
            (args.profiling.trace.is_some(), "--trace"),
            (args.profiling.profile, "--profile"),
            (args.profiling.verbose, "--verbose"),
            (args.plan, "--plan"),
            (args.devices.is_some(), "--devices"),
            (args.graph.is_some(), "the graph file"),
            (p.algorithm.is_some(), "--algorithm"),
            (p.step.is_some(), "--step"),
            (p.exponential, "--exponential"),
            (p.hu_conversion.is_some(), "--hu-conversion"),
            (p.mu_water.is_some(), "--mu-water"),
            (im.intensity_scale.is_some(), "--intensity-scale"),
            (im.autoscale, "--autoscale"),
        ]
        .into_iter()
        .filter_map(|(given, name)| given.then_some(name))
        .collect();
        if !ignored.is_empty() {
            w.push(format!(
                "{} ignored: --geometry-only renders nothing",
                match ignored.as_slice() {
                    [one] => format!("{one} is"),
                    many => format!("{} are", many.join(", ")),
                }
            ));
        }
    }
    w
}

/// The graph to render: the file's or the built-in one, with the flags' options applied.
pub fn job_graph(
    args: &RenderArgs,
    job: &Job,
    notes: &mut Vec<String>,
) -> Result<drr::DrrGraph, DrrError> {
    job_graph_with(args, &job.options, notes)
}

/// As [`job_graph`], with `options` in place of the job's (a chosen default model).
pub fn job_graph_with(
    args: &RenderArgs,
    options: &drr::scene::RenderOptions,
    notes: &mut Vec<String>,
) -> Result<drr::DrrGraph, DrrError> {
    let mut graph = match &args.graph {
        Some(path) => drr::load_graph(path)?,
        None => drr::parse_graph("graphs/default.ron", drr::DEFAULT_GRAPH)?,
    };
    // The options come from the flags (and the scene's physics): name the flags.
    notes.extend(drr::scene::apply_options(&mut graph, options).map_err(for_flags)?);
    if !args.xray.is_empty() {
        // The views (a scatter width in mm needs their pixel pitch) and the label volume, from
        // the flags or the scene.
        let job = resolve(args)?;
        let pitch = match args.xray.scatter_sigma_mm {
            Some(_) => pixel_pitch_mm(&job.projections())?,
            None => [1.0; 2],
        };
        let mut physics = args.xray.options(pitch);
        if let (Some(s), Some(l)) = (&mut physics.spectral, &job.labels) {
            s.materials = l.materials.materials.clone();
            s.source = drr::physics::MaterialSource::Labels;
        }
        graph = drr::physics::apply_physics(&graph, &physics).map_err(for_flags)?;
    }
    Ok(graph)
}

/// The detector's pixel pitch (rows, columns; mm at the detector plane), which every view
/// must share.
fn pixel_pitch_mm(views: &[Projection]) -> Result<[f64; 2], DrrError> {
    let pitch =
        |p: &Projection| [p.row_step_in_world, p.col_step_in_world].map(drr::geometry::norm);
    let first = views.first().map(pitch).unwrap_or([1.0; 2]);
    if let Some(p) = views
        .iter()
        .map(pitch)
        .find(|&p| (0..2).any(|k| (p[k] - first[k]).abs() > 1e-9 * first[k].max(p[k])))
    {
        return Err(usage(format!(
            "--scatter-sigma-mm: the views' pixels differ ({} x {} mm and {} x {} mm); give \
             --scatter-sigma in pixels",
            first[0], first[1], p[0], p[1]
        )));
    }
    Ok(first)
}

/// The ray model of a graph's marches, for the summary: "exact" or "trilinear, step 0.5".
pub fn model_of(graph: &drr::DrrGraph) -> String {
    let mut models: Vec<String> = graph
        .nodes()
        .filter_map(|(_, n)| match &n.node {
            drr::DrrNode::RayMarch(r) => Some(match r.model {
                drr::brick::Model::Exact => "exact".to_string(),
                m => format!(
                    "{}, step {} voxel{}",
                    format!("{m:?}").to_ascii_lowercase(),
                    r.step_voxels,
                    if r.step_voxels == 1.0 { "" } else { "s" }
                ),
            }),
            _ => None,
        })
        .collect();
    models.dedup();
    models.join(" and ")
}

/// The ray model the built-in graph uses on `devices` when the flags name none: exact on a
/// set of CPUs only (there trilinear sampling at half a voxel costs several times more for
/// errors of the same order: README, Ray models), the graph's trilinear march elsewhere.
/// Returns the options to render with and why, for the summary.
/// `cpu_only`: every device that renders is a CPU (under mpirun, on every rank).
pub fn default_model(
    args: &RenderArgs,
    job: &Job,
    cpu_only: bool,
) -> (drr::scene::RenderOptions, Option<String>) {
    let p = &args.volume.physics;
    let mut options = job.options.clone();
    if args.graph.is_some() || p.algorithm.is_some() || p.step.is_some() {
        return (options, None);
    }
    if cpu_only {
        options.model = Some(drr::brick::Model::Exact);
        return (
            options,
            Some(
                "the default where only CPUs render: faster there than trilinear at step 0.5, \
                 with the same error against the truth; --algorithm trilinear for the graph's"
                    .into(),
            ),
        );
    }
    (
        options,
        Some("the built-in graph's, the default where a GPU renders".into()),
    )
}

/// The built-in graph on CPUs only stores the volume as int16 (each brick scaled to its largest
/// |value|): a quarter less time for exact and trilinear on a real CT, half the bytes read,
/// images within 1e-5 of the peak of float32's. Returns whether a march was changed.
pub fn store_int16(graph: &mut drr::DrrGraph) -> bool {
    let ids: Vec<_> = graph.nodes().map(|(i, _)| i).collect();
    let mut changed = false;
    for i in ids {
        if let drr::DrrNode::RayMarch(r) = graph.node_mut(i) {
            if r.storage == drr::vocab::Storage::F32 {
                r.storage = drr::vocab::Storage::I16;
                changed = true;
            }
        }
    }
    changed
}

/// Whether `devices` are all CPUs (none: no device chose, so not).
pub fn cpu_only(devices: &[DeviceInfo]) -> bool {
    !devices.is_empty() && devices.iter().all(|d| d.kind == DeviceKind::Cpu)
}

/// The first view the geometry flags describe (with plastimatch's defaults, the isocentre at
/// the world origin until [`Job::frame`] moves it), checked.
pub fn cone_beam(g: &GeometryArgs) -> Result<ConeBeam, DrrError> {
    let isocenter_mm: Vec3 = match g.isocenter {
        Some(Isocenter::At(p)) => p,
        Some(Isocenter::Centre) | None => [0.0; 3],
    };
    let base = ConeBeam {
        sad_mm: g.sad.unwrap_or(1000.0),
        sid_mm: g.sid.unwrap_or(1500.0),
        dim: g.dim.unwrap_or([512, 512]),
        detector_size_mm: g.detector_size.unwrap_or([600.0, 600.0]),
        image_center_px: g.image_center,
        isocenter_mm,
        gantry_angle_deg: g.gantry_angle.unwrap_or(0.0),
        nrm: g.nrm,
        vup: g.vup.unwrap_or([0.0, 0.0, 1.0]),
        parallel: g.parallel,
    };
    base.validate().map_err(|e| for_flags(e.into()))?;
    Ok(base)
}

/// The largest detector of the views as rendered (the isocentre does not change it).
pub fn max_detector(job: &Job) -> [usize; 2] {
    let p = job.projections();
    [
        p.iter().map(|v| v.rows).max().unwrap_or(1),
        p.iter().map(|v| v.cols).max().unwrap_or(1),
    ]
}
