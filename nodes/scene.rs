//! What to render and how: the physics options that command-line flags apply to a pipeline
//! graph, masks, and the RON scene file (volume, physics, pose and views in one place).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::brick::Model;
use crate::geometry::{ConeBeam, Pose, Projection, Vec3};
use crate::render::{DrrError, DrrGraph};
use crate::vocab::{DrrNode, GlobalFilter, GlobalOp, PreFilter, PreOp};
use crate::volume::Volume;

pub use crate::volume::MU_WATER_PER_MM;

/// How voxel values become attenuation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum HuConversion {
    /// mu = mu_water (1 + HU / 1000), clamped at 0.
    Linear { mu_water_per_mm: f32 },
    /// Voxel values already are attenuation in 1/mm.
    None,
}

impl HuConversion {
    /// The voxel value that attenuates nothing (what a mask puts outside its labels).
    pub fn air_value(&self) -> f32 {
        match self {
            HuConversion::Linear { .. } => -1000.0,
            HuConversion::None => 0.0,
        }
    }
}

/// Physics and ray-model choices that override a graph's own (the `render` flags).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RenderOptions {
    pub model: Option<Model>,
    pub step_voxels: Option<f32>,
    pub hu_conversion: Option<HuConversion>,
    /// Output the transmitted fraction exp(-line integral) instead of the line integral.
    pub exponential: bool,
}

/// Applies `opts` to `graph`: ray models and steps on every RayMarch, the HU conversion on the
/// pre-filters (a missing one is inserted after the split), Beer-Lambert at the end. Returns
/// what was changed, for the user.
pub fn apply_options(graph: &mut DrrGraph, opts: &RenderOptions) -> Result<Vec<String>, DrrError> {
    let mut notes = Vec::new();
    let invalid = |m: String| DrrError::Invalid(m);
    if let Some(step) = opts.step_voxels {
        if !(step.is_finite() && step > 0.0 && step <= 100.0) {
            return Err(invalid(format!(
                "--step {step}: must be greater than 0 and at most 100 voxels"
            )));
        }
    }
    let ids: Vec<_> = graph.nodes().map(|(i, _)| i).collect();
    let mut split = None;
    let mut converted = false;
    for &i in &ids {
        match graph.node_mut(i) {
            DrrNode::RayMarch(r) => {
                if let Some(m) = opts.model {
                    r.model = m;
                }
                if let Some(s) = opts.step_voxels {
                    r.step_voxels = s;
                }
            }
            DrrNode::PreFilter(p) => {
                if let Some(hu) = opts.hu_conversion {
                    let before = p.ops.len();
                    match hu {
                        HuConversion::None => {
                            p.ops.retain(|op| !matches!(op, PreOp::HuToMu { .. }))
                        }
                        HuConversion::Linear { mu_water_per_mm } => {
                            for op in &mut p.ops {
                                if let PreOp::HuToMu { mu_water_per_mm: m } = op {
                                    *m = mu_water_per_mm;
                                    converted = true;
                                }
                            }
                        }
                    }
                    if p.ops.len() != before {
                        notes.push("--hu-conversion none: removed the HU->mu pre-filter".into());
                    }
                }
            }
            DrrNode::Decompose(_) => split = Some(i),
            _ => {}
        }
    }
    if let (Some(HuConversion::Linear { mu_water_per_mm }), false) = (opts.hu_conversion, converted)
    {
        let split = split.ok_or_else(|| invalid("the graph has no Decompose node".into()))?;
        let node = DrrNode::PreFilter(PreFilter {
            ops: vec![PreOp::HuToMu { mu_water_per_mm }],
        });
        graph
            .splice_after(split, 0, "hu_to_mu", node)
            .map_err(invalid)?;
        notes.push("--hu-conversion linear: inserted a HU->mu pre-filter".into());
    }
    if opts.exponential {
        let out = graph.output;
        let already = matches!(graph.node(out).node, DrrNode::GlobalFilter(ref g) if g.ops.first() == Some(&GlobalOp::BeerLambert));
        if !already {
            match graph.node_mut(out) {
                DrrNode::GlobalFilter(g) => g.ops.insert(0, GlobalOp::BeerLambert),
                _ => {
                    let node = DrrNode::GlobalFilter(GlobalFilter {
                        ops: vec![GlobalOp::BeerLambert],
                        on: Default::default(),
                    });
                    graph
                        .splice_after(out, 0, "exponential", node)
                        .map_err(invalid)?;
                }
            }
        }
    }
    Ok(notes)
}

/// The volume with every voxel whose label is not in `labels` set to `air` (so it attenuates
/// nothing). The mask must lie on the same grid.
pub fn apply_mask(
    volume: &Volume,
    mask: &Volume,
    labels: &[i64],
    air: f32,
) -> Result<Volume, DrrError> {
    let bad = |m: String| DrrError::Invalid(format!("--mask: {m}"));
    if labels.is_empty() {
        return Err(bad("--labels lists no labels".into()));
    }
    if mask.dims != volume.dims {
        return Err(bad(format!(
            "mask dims {:?} differ from the volume's {:?}",
            mask.dims, volume.dims
        )));
    }
    let (a, b) = (mask.world_from_index(), volume.world_from_index());
    let far = (0..3).any(|r| {
        (a.t[r] - b.t[r]).abs() > 1e-3 || (0..3).any(|c| (a.m[r][c] - b.m[r][c]).abs() > 1e-6)
    });
    if far {
        return Err(bad(format!(
            "mask grid (origin {:?}, spacing {:?}) differs from the volume's (origin {:?}, spacing {:?})",
            mask.origin_mm, mask.spacing_mm, volume.origin_mm, volume.spacing_mm
        )));
    }
    let mut data = Vec::with_capacity(volume.voxel_count());
    for (i, (&v, &m)) in volume.data.iter().zip(mask.data.iter()).enumerate() {
        if m.fract() != 0.0 {
            return Err(bad(format!("voxel {i} has label {m}, not an integer")));
        }
        data.push(if labels.contains(&(m as i64)) { v } else { air });
    }
    Ok(Volume {
        data: data.into(),
        ..volume.clone()
    })
}

/// Parses `--labels 1,3,7`.
pub fn parse_labels(s: &str) -> Result<Vec<i64>, String> {
    let v: Result<Vec<i64>, _> = s
        .split([',', ' '])
        .filter(|p| !p.is_empty())
        .map(|p| p.trim().parse::<i64>())
        .collect();
    match v {
        Ok(v) if !v.is_empty() => Ok(v),
        Ok(_) => Err(format!("\"{s}\": no labels")),
        Err(_) => Err(format!(
            "\"{s}\" is not a list of integer labels like 1,3,7"
        )),
    }
}

// ---------------------------------------------------------------------------------------------
// The RON scene file

pub const SCENE_VERSION: u32 = 1;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum VolumeSource {
    /// The built-in thorax phantom on a grid of (x, y, z) voxels.
    Phantom { dims: [usize; 3] },
    /// A volume file (NIfTI, DICOM directory, MetaImage, NRRD); relative to the scene file.
    File(PathBuf),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaskSpec {
    pub path: PathBuf,
    pub labels: Vec<i64>,
}

/// One view of a scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ViewSpec {
    /// plastimatch's parameters (see README: Geometry).
    ConeBeam(ConeBeam),
    /// A pinhole camera x ~ K (R X + t), pixel (col, row), detector `sid_mm` in front.
    Camera {
        k: [[f64; 3]; 3],
        r: [[f64; 3]; 3],
        t: Vec3,
        dim: [usize; 2],
        sid_mm: f64,
    },
    /// A 3x4 projection matrix (c w, r w, w) = P (x, y, z, 1).
    Matrix {
        p: [[f64; 4]; 3],
        dim: [usize; 2],
        sid_mm: f64,
    },
}

impl ViewSpec {
    pub fn projection(&self) -> Result<Projection, DrrError> {
        let invalid = |e: crate::geometry::GeometryError| DrrError::Invalid(e.to_string());
        match self {
            ViewSpec::ConeBeam(c) => {
                c.validate().map_err(invalid)?;
                Ok(c.projection())
            }
            ViewSpec::Camera {
                k,
                r,
                t,
                dim,
                sid_mm,
            } => Projection::from_camera(*k, *r, *t, dim[0], dim[1], *sid_mm).map_err(invalid),
            ViewSpec::Matrix { p, dim, sid_mm } => {
                Projection::from_matrix(*p, dim[0], dim[1], *sid_mm).map_err(invalid)
            }
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneFile {
    pub version: u32,
    pub volume: VolumeSource,
    #[serde(default)]
    pub hu_conversion: Option<HuConversion>,
    #[serde(default)]
    pub mask: Option<MaskSpec>,
    #[serde(default)]
    pub pose: Option<Pose>,
    #[serde(default)]
    pub exponential: bool,
    pub views: Vec<ViewSpec>,
}

impl SceneFile {
    /// Reads a scene file; problems are reported with file:line:col; relative paths are
    /// resolved against the file's directory.
    pub fn load(path: &Path) -> Result<SceneFile, DrrError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| DrrError::Io {
            path: file.clone(),
            message: e.to_string(),
        })?;
        let mut scene = SceneFile::parse(&file, &text)?;
        let dir = path.parent().unwrap_or(Path::new("."));
        if let VolumeSource::File(p) = &mut scene.volume {
            if p.is_relative() {
                *p = dir.join(&*p);
            }
        }
        if let Some(m) = &mut scene.mask {
            if m.path.is_relative() {
                m.path = dir.join(&m.path);
            }
        }
        Ok(scene)
    }

    pub fn parse(file: &str, text: &str) -> Result<SceneFile, DrrError> {
        let at = |p: drr_engine::Problem| {
            let pos = p.pos.map_or(String::new(), |pos| format!(":{pos}"));
            let help = p.help.map_or(String::new(), |h| format!("\n  help: {h}"));
            DrrError::Invalid(format!("{file}{pos}: {}{help}", p.message))
        };
        let scene: SceneFile = drr_engine::graph::from_ron(text).map_err(at)?;
        if scene.version != SCENE_VERSION {
            return Err(DrrError::Invalid(format!(
                "{file}: unknown scene version {}; this drr reads version {SCENE_VERSION}",
                scene.version
            )));
        }
        if scene.views.is_empty() {
            return Err(DrrError::Invalid(format!("{file}: the scene has no views")));
        }
        if let VolumeSource::Phantom { dims } = scene.volume {
            crate::phantom::check_dims(dims).map_err(|e| {
                DrrError::Invalid(format!("{file}: volume: Phantom(dims: ...): {e}"))
            })?;
        }
        Ok(scene)
    }
}
