//! What to render and how: the physics options that command-line flags apply to a pipeline
//! graph, masks, and the RON scene file (volume, physics, pose and views in one place).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use drr_engine::Position;

use crate::brick::Model;
use crate::geometry::{ConeBeam, GeometryError, Pose, Projection, Vec3};
use crate::render::{DrrError, DrrGraph};
use crate::vocab::{DrrNode, GlobalFilter, GlobalOp, PreFilter, PreOp};
use crate::volume::Volume;
use crate::volume::VolumeError;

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

/// Why [`RenderOptions`] cannot be applied to a graph. Fields as [`RenderOptions`] names them.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum OptionsError {
    #[error("step_voxels {value}: must be greater than 0 and at most 100 voxels")]
    Step { value: f32 },
    #[error("hu_conversion: the graph has no Decompose node to insert a HU->mu pre-filter after")]
    NoDecompose,
    /// The graph would not take the node an option inserts (`node`: its name).
    #[error("cannot insert `{node}`: {source}")]
    Insert {
        node: &'static str,
        source: drr_engine::graph::SpliceError,
    },
}

impl OptionsError {
    pub fn field(&self) -> Option<&'static str> {
        match self {
            OptionsError::Step { .. } => Some("step_voxels"),
            OptionsError::NoDecompose => Some("hu_conversion"),
            OptionsError::Insert { .. } => None,
        }
    }

    /// The message with `name` in the field's place.
    pub fn message_as(&self, name: &str) -> String {
        match self {
            OptionsError::Step { value } => {
                format!("{name} {value}: must be greater than 0 and at most 100 voxels")
            }
            OptionsError::NoDecompose => format!(
                "{name}: the graph has no Decompose node to insert a HU->mu pre-filter after"
            ),
            e => format!("{name}: {e}"),
        }
    }
}

/// Why a label mask cannot be applied.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum MaskError {
    #[error("labels: none given")]
    NoLabels,
    #[error("mask: its dims {mask:?} differ from the volume's {volume:?}")]
    Dims {
        mask: [usize; 3],
        volume: [usize; 3],
    },
    #[error(
        "mask: its grid (origin {mask_origin_mm:?}, spacing {mask_spacing_mm:?}) differs from the volume's (origin {origin_mm:?}, spacing {spacing_mm:?})"
    )]
    Grid {
        mask_origin_mm: Vec3,
        mask_spacing_mm: [f64; 3],
        origin_mm: Vec3,
        spacing_mm: [f64; 3],
    },
    #[error("mask: voxel {voxel} has label {value}, not an integer")]
    NotInteger { voxel: usize, value: f32 },
}

impl MaskError {
    pub fn field(&self) -> &'static str {
        match self {
            MaskError::NoLabels => "labels",
            _ => "mask",
        }
    }

    /// The message with `name` in the field's place.
    pub fn message_as(&self, name: &str) -> String {
        let text = self.to_string();
        let rest = text.split_once(": ").map_or(text.as_str(), |(_, r)| r);
        format!("{name}: {rest}")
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
    if let Some(step) = opts.step_voxels {
        if !(step.is_finite() && step > 0.0 && step <= 100.0) {
            return Err(OptionsError::Step { value: step }.into());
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
        let split = split.ok_or(OptionsError::NoDecompose)?;
        let node = DrrNode::PreFilter(PreFilter {
            ops: vec![PreOp::HuToMu { mu_water_per_mm }],
        });
        graph
            .splice_after(split, 0, "hu_to_mu", node)
            .map_err(|source| OptionsError::Insert {
                node: "hu_to_mu",
                source,
            })?;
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
                        .map_err(|source| OptionsError::Insert {
                            node: "exponential",
                            source,
                        })?;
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
    if labels.is_empty() {
        return Err(MaskError::NoLabels.into());
    }
    if mask.dims != volume.dims {
        return Err(MaskError::Dims {
            mask: mask.dims,
            volume: volume.dims,
        }
        .into());
    }
    let (a, b) = (mask.world_from_index(), volume.world_from_index());
    let far = (0..3).any(|r| {
        (a.t[r] - b.t[r]).abs() > 1e-3 || (0..3).any(|c| (a.m[r][c] - b.m[r][c]).abs() > 1e-6)
    });
    if far {
        return Err(MaskError::Grid {
            mask_origin_mm: mask.origin_mm,
            mask_spacing_mm: mask.spacing_mm,
            origin_mm: volume.origin_mm,
            spacing_mm: volume.spacing_mm,
        }
        .into());
    }
    let mut data = Vec::with_capacity(volume.voxel_count());
    for (i, (&v, &m)) in volume.data.iter().zip(mask.data.iter()).enumerate() {
        if m.fract() != 0.0 {
            return Err(MaskError::NotInteger { voxel: i, value: m }.into());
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

/// Materials from a label volume (rendered with `--spectrum`): the file, on the CT's grid, and
/// what each label is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelMaterialsSpec {
    pub path: PathBuf,
    pub labels: Vec<LabelSpec>,
}

/// One label: a built-in material, its density fixed (g/cm³) or, without one, from HU.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelSpec {
    pub label: i64,
    pub material: String,
    #[serde(default)]
    pub density_g_cm3: Option<f64>,
}

impl LabelMaterialsSpec {
    pub fn materials(
        &self,
    ) -> Result<crate::physics::LabelMaterials, crate::physics::PhysicsError> {
        let labels: Vec<(i64, String, Option<f64>)> = self
            .labels
            .iter()
            .map(|l| (l.label, l.material.clone(), l.density_g_cm3))
            .collect();
        crate::physics::LabelMaterials::new(&labels)
    }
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
    pub fn projection(&self) -> Result<Projection, GeometryError> {
        match self {
            ViewSpec::ConeBeam(c) => {
                c.validate()?;
                Ok(c.projection())
            }
            ViewSpec::Camera {
                k,
                r,
                t,
                dim,
                sid_mm,
            } => Projection::from_camera(*k, *r, *t, dim[0], dim[1], *sid_mm),
            ViewSpec::Matrix { p, dim, sid_mm } => {
                Projection::from_matrix(*p, dim[0], dim[1], *sid_mm)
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
    pub label_materials: Option<LabelMaterialsSpec>,
    #[serde(default)]
    pub pose: Option<Pose>,
    #[serde(default)]
    pub exponential: bool,
    pub views: Vec<ViewSpec>,
}

/// Why a scene file cannot be used: always `file:line:col` of the offending field (where the
/// file spells it), and the field as the file names it (`views[0].sad_mm`).
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{}: {source}", .file.display())]
    Io {
        file: PathBuf,
        source: std::io::Error,
    },
    /// Not RON, or not the schema (ron's message, with the valid alternatives).
    #[error("{file}{}: {message}{}", at(.pos), help_line(.help))]
    Parse {
        file: String,
        pos: Option<Position>,
        message: String,
        help: Option<String>,
    },
    #[error("{file}{}: unknown scene version {found}; this drr reads version {SCENE_VERSION}", at(.pos))]
    Version {
        file: String,
        pos: Option<Position>,
        found: u32,
    },
    #[error("{file}{}: the scene has no views", at(.pos))]
    NoViews { file: String, pos: Option<Position> },
    /// A view's geometry: `views[index]` and its field.
    #[error("{file}{}: views[{index}]{}", at(.pos), view_message(.source))]
    View {
        file: String,
        pos: Option<Position>,
        index: usize,
        source: Box<GeometryError>,
    },
    #[error("{file}{}: volume: Phantom(dims: ...): {}", at(.pos), phantom_message(.source))]
    Phantom {
        file: String,
        pos: Option<Position>,
        source: VolumeError,
    },
    /// Any other field (`mask.labels`): its path in the file, and what is wrong.
    #[error("{file}{}: {field}: {message}", at(.pos))]
    Field {
        file: String,
        pos: Option<Position>,
        field: String,
        message: String,
    },
}

fn at(pos: &Option<Position>) -> String {
    pos.map_or(String::new(), |p| format!(":{p}"))
}

fn help_line(help: &Option<String>) -> String {
    help.as_ref()
        .map_or(String::new(), |h| format!("\n  help: {h}"))
}

/// `.sad_mm -1 must be positive and finite`, or `: the projection matrix's ...` for a problem
/// of no one field.
fn view_message(e: &GeometryError) -> String {
    match e.field() {
        Some(field) => format!(".{}", e.message_as(field)),
        None => format!(": {}", e.message()),
    }
}

fn phantom_message(e: &VolumeError) -> String {
    match e {
        VolumeError::Field { message, .. } => message.clone(),
    }
}

impl SceneError {
    /// Where in the file, when known.
    pub fn pos(&self) -> Option<Position> {
        match self {
            SceneError::Io { .. } => None,
            SceneError::Parse { pos, .. }
            | SceneError::Version { pos, .. }
            | SceneError::NoViews { pos, .. }
            | SceneError::View { pos, .. }
            | SceneError::Phantom { pos, .. }
            | SceneError::Field { pos, .. } => *pos,
        }
    }
}

impl SceneFile {
    /// Reads a scene file; problems are reported with file:line:col; relative paths are
    /// resolved against the file's directory.
    pub fn load(path: &Path) -> Result<SceneFile, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        let mut scene = SceneFile::parse(&path.display().to_string(), &text)?;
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
        if let Some(l) = &mut scene.label_materials {
            if l.path.is_relative() {
                l.path = dir.join(&l.path);
            }
        }
        Ok(scene)
    }

    /// Parses and checks a scene: every view's geometry, the phantom's size, the mask's labels.
    pub fn parse(file: &str, text: &str) -> Result<SceneFile, SceneError> {
        let file = file.to_string();
        let scene: SceneFile =
            drr_engine::graph::from_ron(text).map_err(|p| SceneError::Parse {
                file: file.clone(),
                pos: p.pos,
                message: p.message,
                help: p.help,
            })?;
        let map = drr_engine::source_map::SourceMap::new(text);
        if scene.version != SCENE_VERSION {
            return Err(SceneError::Version {
                file,
                pos: map.field("version"),
                found: scene.version,
            });
        }
        if scene.views.is_empty() {
            return Err(SceneError::NoViews {
                file,
                pos: map.field("views"),
            });
        }
        for (index, view) in scene.views.iter().enumerate() {
            if let Err(source) = view.projection() {
                // `detector_size_mm[0]` is spelt `detector_size_mm` in the file.
                let field = source.field().unwrap_or("");
                let name = field.split('[').next().unwrap_or(field);
                return Err(SceneError::View {
                    pos: map.list_item_field("views", index, name),
                    file,
                    index,
                    source: Box::new(source),
                });
            }
        }
        if let VolumeSource::Phantom { dims } = scene.volume {
            crate::phantom::check_dims(dims).map_err(|source| SceneError::Phantom {
                file: file.clone(),
                pos: map.section_field("volume", "dims"),
                source,
            })?;
        }
        if let Some(Err(e)) = scene.label_materials.as_ref().map(|l| l.materials()) {
            let message = match e {
                crate::physics::PhysicsError::Field { message, .. } => message,
                e => e.to_string(),
            };
            return Err(SceneError::Field {
                file,
                pos: map.section_field("label_materials", "labels"),
                field: "label_materials.labels".into(),
                message,
            });
        }
        if scene.mask.as_ref().is_some_and(|m| m.labels.is_empty()) {
            return Err(SceneError::Field {
                file,
                pos: map.section_field("mask", "labels"),
                field: "mask.labels".into(),
                message: "none given".into(),
            });
        }
        Ok(scene)
    }
}
