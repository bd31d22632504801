//! The DRR vocabulary: the nodes a pipeline graph is written in, as RON reads them.
//!
//! `Decompose` splits the volume into bricks, `PreFilter` runs per brick once per volume,
//! `RayMarch` renders a brick into its tile each frame, `PostFilter` runs per tile,
//! `Composite` adds the tiles (line integrals are sums) and `GlobalFilter` finishes the image.

use std::sync::Arc;

use drr_engine::node::{DeviceSelector, PlacementRequest};
use drr_engine::{
    Arg, Describe, DescribeCtx, DeviceInfo, DeviceKind, HostBytes, ImageFormat, MemDesc, Node,
    NodeError, ParamProblem, Part, Port, PortKind, RecordCtx, SplitCtx, Stage, port,
};
use serde::{Deserialize, Serialize};

use crate::brick::{Brick, Model, longest_axis, split_axis};
use crate::geometry::{Affine, Projection, Source, Vec3, add, dot, scale, sub};
use crate::kernels;
use crate::volume::Volume;

/// What a session renders: the volume, and the largest detector its frames will use.
pub struct Scene {
    pub volume: Arc<Volume>,
    /// Detector (rows, cols) that tiles and images are sized for.
    pub detector: [usize; 2],
}

/// What changes per frame: the detector and source, and where the volume is in the world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub projection: Projection,
    /// The volume's pose: maps its own world coordinates (as scanned) to where it is now.
    pub world_from_volume: Affine,
}

impl View {
    pub fn new(projection: Projection) -> View {
        View {
            projection,
            world_from_volume: Affine::IDENTITY,
        }
    }

    /// Voxel index -> world for this view's pose, and its inverse.
    pub fn index_transforms(&self, volume: &Volume) -> Option<(Affine, Affine)> {
        let world = volume.world_from_index().then(&self.world_from_volume);
        Some((world, world.inverse()?))
    }
}

/// The part of the detector a tile covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct TileRect {
    pub row0: usize,
    pub col0: usize,
    pub rows: usize,
    pub cols: usize,
}

impl TileRect {
    pub fn is_empty(&self) -> bool {
        self.rows == 0 || self.cols == 0
    }
    pub fn pixels(&self) -> usize {
        self.rows * self.cols
    }
}

/// What an image's values are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ImageKind {
    /// Line integral of attenuation, dimensionless (mm times 1/mm).
    LineIntegral,
    /// Transmitted fraction exp(-line integral), in [0, 1].
    Transmission,
    /// Display values in [0, 65535] after a 16-bit window.
    Display16,
    /// Anything else (after gain/offset or inversion).
    Other,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ImageMeta {
    pub rows: usize,
    pub cols: usize,
    pub kind: ImageKind,
    /// The window a Window16 mapped to [0, 65535], if known on the host.
    pub window: Option<(f32, f32)>,
}

// ---------------------------------------------------------------------------------------------
// RON schema

fn one() -> u32 {
    1
}
fn half() -> f32 {
    0.5
}

/// Whether a node is pruned or placed somewhere specific.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum On {
    /// The host, with the Rust reference kernels (the paper composites on the CPU).
    #[default]
    Host,
    /// The first device of this type (`Gpu`, `Cpu`).
    Kind(DeviceKind),
    /// The device with this index in `drr devices`.
    Index(usize),
    /// The first device whose name contains this text.
    Name(String),
}

impl On {
    fn request(&self) -> PlacementRequest {
        match self {
            On::Host => PlacementRequest::Host,
            On::Kind(k) => PlacementRequest::Device(DeviceSelector::Kind(*k)),
            On::Index(i) => PlacementRequest::Device(DeviceSelector::Index(*i)),
            On::Name(n) => PlacementRequest::Device(DeviceSelector::Name(n.clone())),
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Axis {
    /// The longest axis, which keeps bricks compact.
    #[default]
    Auto,
    X,
    Y,
    Z,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Policy {
    /// Equal bricks on every device.
    #[default]
    Equal,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Decompose {
    #[serde(default)]
    pub policy: Policy,
    /// Bricks per device (more bricks: smaller tiles and finer culling).
    #[serde(default = "one")]
    pub bricks_per_device: u32,
    #[serde(default)]
    pub axis: Axis,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PreOp {
    /// mu = mu_water * (1 + HU / 1000), clamped at 0.
    HuToMu {
        mu_water_per_mm: f32,
    },
    GainOffset {
        gain: f32,
        offset: f32,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreFilter {
    pub ops: Vec<PreOp>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Sampler {
    /// 3D images on GPUs, buffers on CPUs (whose image sampling is emulated in software).
    #[default]
    Auto,
    Buffer,
    Image,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RayMarch {
    #[serde(default = "trilinear")]
    pub model: Model,
    /// Distance between samples, in units of the smallest voxel spacing.
    #[serde(default = "half")]
    pub step_voxels: f32,
    #[serde(default)]
    pub sampler: Sampler,
}

fn trilinear() -> Model {
    Model::Trilinear
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PostOp {
    GainOffset { gain: f32, offset: f32 },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PostFilter {
    pub ops: Vec<PostOp>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Composite {
    #[serde(default)]
    pub on: On,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum GlobalOp {
    /// exp(-x): the transmitted fraction.
    BeerLambert,
    /// 1 - x.
    Invert,
    GainOffset {
        gain: f32,
        offset: f32,
    },
    /// [low, high] -> [0, 65535], clamped.
    Window16 {
        low: f32,
        high: f32,
    },
    /// The image's [min, max] -> [0, 65535].
    Window16Auto,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GlobalFilter {
    pub ops: Vec<GlobalOp>,
    #[serde(default)]
    pub on: On,
}

/// A node of a DRR pipeline graph.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum DrrNode {
    Decompose(Decompose),
    PreFilter(PreFilter),
    RayMarch(RayMarch),
    PostFilter(PostFilter),
    Composite(Composite),
    GlobalFilter(GlobalFilter),
}

// ---------------------------------------------------------------------------------------------
// Ports

const BRICKS_OUT: &[Port] = &[port("bricks", PortKind::Brick)];
const BRICK_IN: &[Port] = &[port("brick", PortKind::Brick)];
const BRICK_OUT: &[Port] = &[port("brick", PortKind::Brick)];
const TILE_IN: &[Port] = &[port("tile", PortKind::Tile)];
const TILE_OUT: &[Port] = &[port("tile", PortKind::Tile)];
const TILES_IN: &[Port] = &[port("tiles", PortKind::Tile)];
const IMAGE_IN: &[Port] = &[port("image", PortKind::Image)];
const IMAGE_OUT: &[Port] = &[port("image", PortKind::Image)];

fn problem(field: &'static str, message: impl Into<String>) -> ParamProblem {
    ParamProblem {
        field,
        message: message.into(),
    }
}

fn finite(field: &'static str, v: f32, out: &mut Vec<ParamProblem>) {
    if !v.is_finite() {
        out.push(problem(field, format!("{v} is not a finite number")));
    }
}

/// Launch size for element-wise kernels.
fn linear_global(n: usize) -> [usize; 3] {
    [n.max(1), 1, 1]
}

impl Node for DrrNode {
    fn kind(&self) -> &'static str {
        match self {
            DrrNode::Decompose(_) => "Decompose",
            DrrNode::PreFilter(_) => "PreFilter",
            DrrNode::RayMarch(_) => "RayMarch",
            DrrNode::PostFilter(_) => "PostFilter",
            DrrNode::Composite(_) => "Composite",
            DrrNode::GlobalFilter(_) => "GlobalFilter",
        }
    }

    fn inputs(&self) -> &'static [Port] {
        match self {
            DrrNode::Decompose(_) => &[],
            DrrNode::PreFilter(_) | DrrNode::RayMarch(_) => BRICK_IN,
            DrrNode::PostFilter(_) => TILE_IN,
            DrrNode::Composite(_) => TILES_IN,
            DrrNode::GlobalFilter(_) => IMAGE_IN,
        }
    }

    fn outputs(&self) -> &'static [Port] {
        match self {
            DrrNode::Decompose(_) => BRICKS_OUT,
            DrrNode::PreFilter(_) => BRICK_OUT,
            DrrNode::RayMarch(_) | DrrNode::PostFilter(_) => TILE_OUT,
            DrrNode::Composite(_) | DrrNode::GlobalFilter(_) => IMAGE_OUT,
        }
    }

    fn check(&self) -> Vec<ParamProblem> {
        let mut out = Vec::new();
        match self {
            DrrNode::Decompose(d) => {
                if d.bricks_per_device == 0 || d.bricks_per_device > 4096 {
                    out.push(problem(
                        "bricks_per_device",
                        format!("{} must be between 1 and 4096", d.bricks_per_device),
                    ));
                }
            }
            DrrNode::PreFilter(p) => {
                for op in &p.ops {
                    match op {
                        PreOp::HuToMu { mu_water_per_mm } => {
                            if !(mu_water_per_mm.is_finite() && *mu_water_per_mm > 0.0) {
                                out.push(problem("mu_water_per_mm", format!("{mu_water_per_mm} must be positive (water is about 0.019 /mm at 70 keV)")));
                            }
                        }
                        PreOp::GainOffset { gain, offset } => {
                            finite("gain", *gain, &mut out);
                            finite("offset", *offset, &mut out);
                        }
                    }
                }
            }
            DrrNode::RayMarch(r) => {
                if !(r.step_voxels.is_finite() && r.step_voxels > 0.0) {
                    out.push(problem(
                        "step_voxels",
                        format!("{} must be greater than 0", r.step_voxels),
                    ));
                } else if r.step_voxels > 100.0 {
                    out.push(problem(
                        "step_voxels",
                        format!(
                            "{} voxels skips nearly everything; use at most 100",
                            r.step_voxels
                        ),
                    ));
                }
            }
            DrrNode::PostFilter(p) => {
                for op in &p.ops {
                    let PostOp::GainOffset { gain, offset } = op;
                    finite("gain", *gain, &mut out);
                    finite("offset", *offset, &mut out);
                }
            }
            DrrNode::Composite(_) => {}
            DrrNode::GlobalFilter(g) => {
                for op in &g.ops {
                    match op {
                        GlobalOp::GainOffset { gain, offset } => {
                            finite("gain", *gain, &mut out);
                            finite("offset", *offset, &mut out);
                        }
                        GlobalOp::Window16 { low, high } => {
                            finite("low", *low, &mut out);
                            finite("high", *high, &mut out);
                            if high.partial_cmp(low) != Some(std::cmp::Ordering::Greater) {
                                out.push(problem(
                                    "high",
                                    format!("window high {high} must be above low {low}"),
                                ));
                            }
                        }
                        _ => {}
                    }
                }
            }
        }
        out
    }

    fn is_noop(&self) -> bool {
        match self {
            DrrNode::PreFilter(p) => p.ops.is_empty(),
            DrrNode::PostFilter(p) => p.ops.is_empty(),
            DrrNode::GlobalFilter(g) => g.ops.is_empty(),
            _ => false,
        }
    }

    fn placement(&self) -> PlacementRequest {
        match self {
            DrrNode::Composite(c) => c.on.request(),
            DrrNode::GlobalFilter(g) => g.on.request(),
            _ => PlacementRequest::Host,
        }
    }

    fn split(&self, ctx: &SplitCtx<'_>) -> Result<Vec<Part>, NodeError> {
        let DrrNode::Decompose(d) = self else {
            return Err(NodeError::new("only Decompose splits"));
        };
        let scene: &Scene = ctx.scene()?;
        let dims = scene.volume.dims;
        let axis = match d.axis {
            Axis::Auto => longest_axis(dims),
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        };
        let per = d.bricks_per_device as usize;
        let n = (ctx.devices.len() * per).min(dims[axis]);
        let weights = vec![1.0; n];
        let bricks = split_axis(dims, axis, &weights).map_err(NodeError::new)?;
        Ok(bricks
            .into_iter()
            .map(|b| {
                // Consecutive bricks share a device, so a device's bricks are neighbours.
                let device = ctx.devices[(b.index * ctx.devices.len()) / n].id;
                let axis_name = ["x", "y", "z"][axis];
                let summary = format!(
                    "{axis_name} {}..{} of {}, {} voxels stored",
                    b.core_start[axis],
                    b.core_end[axis],
                    dims[axis],
                    b.stored_voxels()
                );
                Part {
                    device,
                    info: Arc::new(b),
                    summary,
                }
            })
            .collect())
    }

    fn describe(&self, ctx: &DescribeCtx<'_>) -> Result<Describe, NodeError> {
        let scene: &Scene = ctx.scene()?;
        let [rows, cols] = scene.detector;
        let image = MemDesc::buffer_f32(rows * cols);
        Ok(match self {
            DrrNode::Decompose(_) => {
                let b: &Brick = ctx.part_info()?;
                Describe {
                    outputs: vec![(MemDesc::buffer_f32(b.stored_voxels()), Stage::Setup)],
                    scratch: vec![],
                }
            }
            DrrNode::PreFilter(_) => Describe {
                outputs: vec![(ctx.input(0)?, Stage::Setup)],
                scratch: vec![],
            },
            DrrNode::RayMarch(r) => {
                let b: &Brick = ctx.part_info()?;
                let scratch = if r.use_image(ctx.device, b)? {
                    vec![(
                        "volume",
                        MemDesc::Image3d {
                            dims: b.stored_dims(),
                            format: ImageFormat::R32F,
                        },
                    )]
                } else {
                    vec![]
                };
                Describe {
                    outputs: vec![(image, Stage::Frame)],
                    scratch,
                }
            }
            DrrNode::PostFilter(_) => Describe {
                outputs: vec![(ctx.input(0)?, Stage::Frame)],
                scratch: vec![],
            },
            DrrNode::Composite(_) => Describe {
                outputs: vec![(image, Stage::Frame)],
                scratch: vec![],
            },
            DrrNode::GlobalFilter(_) => Describe {
                outputs: vec![(ctx.input(0)?, Stage::Frame)],
                scratch: vec![("limits", MemDesc::buffer_f32(2))],
            },
        })
    }

    fn record_setup(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        match self {
            DrrNode::Decompose(_) => {
                let scene: &Scene = ctx.scene()?;
                let b: &Brick = ctx.part_info()?;
                let voxels = b.extract(&scene.volume);
                ctx.upload(
                    ctx.output(0),
                    HostBytes::from_vec(bytemuck::cast_slice(&voxels).to_vec()),
                );
            }
            DrrNode::PreFilter(p) => {
                let (src, dst) = (ctx.input(0), ctx.output(0));
                let n = ctx.desc(dst).bytes() / 4;
                ctx.copy(src, dst, n * 4);
                for op in &p.ops {
                    match op {
                        PreOp::HuToMu { mu_water_per_mm } => ctx.launch(
                            &kernels::HU_TO_MU,
                            vec![],
                            vec![
                                Arg::ReadWrite(dst),
                                Arg::U32(n as u32),
                                Arg::F32(*mu_water_per_mm),
                            ],
                            linear_global(n),
                            Some([256, 1, 1]),
                        ),
                        PreOp::GainOffset { gain, offset } => ctx.launch(
                            &kernels::GAIN_OFFSET,
                            vec![],
                            vec![
                                Arg::ReadWrite(dst),
                                Arg::U32(n as u32),
                                Arg::F32(*gain),
                                Arg::F32(*offset),
                            ],
                            linear_global(n),
                            Some([256, 1, 1]),
                        ),
                    }
                }
            }
            DrrNode::RayMarch(r) => {
                let b: &Brick = ctx.part_info()?;
                if r.use_image(ctx.device(), b)? {
                    let (src, img) = (ctx.input(0), ctx.scratch(0));
                    ctx.copy(src, img, b.stored_voxels() * 4);
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn record_frame(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        match self {
            DrrNode::RayMarch(r) => r.record(ctx),
            DrrNode::PostFilter(p) => {
                let (src, dst) = (ctx.input(0), ctx.output(0));
                let rect = *ctx
                    .meta::<TileRect>(src)
                    .ok_or_else(|| NodeError::new("tile without a rectangle"))?;
                let bytes = ctx.valid_bytes(src);
                ctx.set_meta(dst, bytes, rect);
                if bytes == 0 {
                    return Ok(());
                }
                ctx.copy(src, dst, bytes);
                let n = bytes / 4;
                for op in &p.ops {
                    let PostOp::GainOffset { gain, offset } = op;
                    ctx.launch(
                        &kernels::GAIN_OFFSET,
                        vec![],
                        vec![
                            Arg::ReadWrite(dst),
                            Arg::U32(n as u32),
                            Arg::F32(*gain),
                            Arg::F32(*offset),
                        ],
                        linear_global(n),
                        Some([256, 1, 1]),
                    );
                }
                Ok(())
            }
            DrrNode::Composite(_) => {
                let view: &View = ctx.view()?;
                let (rows, cols) = (view.projection.rows, view.projection.cols);
                let image = ctx.output(0);
                let n = rows * cols;
                ctx.launch(
                    &kernels::ZERO,
                    vec![],
                    vec![Arg::Write(image), Arg::U32(n as u32)],
                    linear_global(n),
                    Some([256, 1, 1]),
                );
                for &tile in ctx.inputs(0) {
                    let Some(rect) = ctx.meta::<TileRect>(tile).copied() else {
                        continue;
                    };
                    if rect.is_empty() || ctx.valid_bytes(tile) == 0 {
                        continue;
                    }
                    let r = [
                        rect.row0 as i32,
                        rect.col0 as i32,
                        rect.rows as i32,
                        rect.cols as i32,
                    ];
                    ctx.launch(
                        &kernels::ACCUMULATE,
                        vec![],
                        vec![
                            Arg::ReadWrite(image),
                            Arg::Read(tile),
                            Arg::I32x4(r),
                            Arg::U32(cols as u32),
                        ],
                        [rect.cols, rect.rows, 1],
                        Some([16, 16, 1]),
                    );
                }
                ctx.set_meta(
                    image,
                    n * 4,
                    ImageMeta {
                        rows,
                        cols,
                        kind: ImageKind::LineIntegral,
                        window: None,
                    },
                );
                Ok(())
            }
            DrrNode::GlobalFilter(g) => {
                let (src, dst, limits) = (ctx.input(0), ctx.output(0), ctx.scratch(0));
                let mut meta = *ctx
                    .meta::<ImageMeta>(src)
                    .ok_or_else(|| NodeError::new("image without a shape"))?;
                let n = meta.rows * meta.cols;
                ctx.copy(src, dst, n * 4);
                for op in &g.ops {
                    let (kernel, mut args, defines) = match op {
                        GlobalOp::BeerLambert => {
                            meta.kind = ImageKind::Transmission;
                            (&kernels::BEER_LAMBERT, vec![], vec![])
                        }
                        GlobalOp::Invert => {
                            meta.kind = ImageKind::Other;
                            (&kernels::INVERT, vec![], vec![])
                        }
                        GlobalOp::GainOffset { gain, offset } => {
                            meta.kind = ImageKind::Other;
                            (
                                &kernels::GAIN_OFFSET,
                                vec![Arg::F32(*gain), Arg::F32(*offset)],
                                vec![],
                            )
                        }
                        GlobalOp::Window16 { low, high } => {
                            meta.kind = ImageKind::Display16;
                            meta.window = Some((*low, *high));
                            (
                                &kernels::WINDOW16,
                                vec![Arg::F32(*low), Arg::F32(*high), Arg::Read(limits)],
                                vec![],
                            )
                        }
                        GlobalOp::Window16Auto => {
                            ctx.launch(
                                &kernels::MIN_MAX,
                                vec![("WG", "256".to_string())],
                                vec![Arg::Read(dst), Arg::U32(n as u32), Arg::Write(limits)],
                                [256, 1, 1],
                                Some([256, 1, 1]),
                            );
                            meta.kind = ImageKind::Display16;
                            meta.window = None;
                            (
                                &kernels::WINDOW16,
                                vec![Arg::F32(0.0), Arg::F32(1.0), Arg::Read(limits)],
                                vec![("AUTO_WINDOW", "1".to_string())],
                            )
                        }
                    };
                    let mut full = vec![Arg::ReadWrite(dst), Arg::U32(n as u32)];
                    full.append(&mut args);
                    ctx.launch(kernel, defines, full, linear_global(n), Some([256, 1, 1]));
                }
                ctx.set_meta(dst, n * 4, meta);
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Ray marching

/// The march kernel's arguments for one brick and view, and the detector rectangle the brick
/// can reach (None: it misses the detector). Computed in f64: positions relative to the volume
/// centre, each ray anchored where it crosses a virtual detector through the centre (see
/// kernels/march.cl).
pub fn march_args(
    volume: &Volume,
    brick: &Brick,
    model: Model,
    step_voxels: f32,
    view: &View,
) -> Option<kernels::MarchArgs> {
    let proj = &view.projection;
    let (world, to_index) = view.index_transforms(volume)?;
    let rect = tile_rect(volume, brick, model, view)?;
    let vd = volume.dims;
    let centre = [0, 1, 2].map(|k| (vd[k] as f64 - 1.0) / 2.0);
    let centre_w = world.apply(centre);
    let normal = proj.normal();
    let rel = |p_w: Vec3| sub(to_index.apply(p_w), centre);
    let f4 = |v: Vec3, w: f32| [v[0] as f32, v[1] as f32, v[2] as f32, w];
    let p00 = proj.pixel00_in_world;
    let (d00, a00_w, acol, arow, t_det) = match proj.source {
        Source::Point(s) => {
            let along = dot(sub(p00, s), normal);
            if along.abs() < 1e-12 {
                return None; // source on the detector plane: no ray reaches it
            }
            // The plane through the centre parallel to the detector meets ray (r, c) at
            // s + m (p(r, c) - s), a lattice with steps m times the detector's. A centre
            // behind the source falls back to anchors just in front of it.
            let m = (dot(sub(centre_w, s), normal) / along).max(1e-6);
            let a00_w = add(s, scale(sub(p00, s), m));
            let d00 = to_index.linear(sub(a00_w, s));
            (
                f4(d00, 1.0),
                a00_w,
                scale(proj.col_step_in_world, m),
                scale(proj.row_step_in_world, m),
                1.0 / m - 1.0,
            )
        }
        Source::Direction(u) => {
            let across = dot(u, normal);
            if across.abs() < 1e-12 {
                return None; // rays parallel to the detector
            }
            let lambda = dot(sub(p00, centre_w), normal) / across;
            let reach = lambda.abs() + volume.diagonal_mm() + 1.0;
            let a00_w = sub(p00, scale(u, lambda));
            (
                f4(to_index.linear(scale(u, reach)), 0.0),
                a00_w,
                proj.col_step_in_world,
                proj.row_step_in_world,
                lambda / reach,
            )
        }
    };
    let (lo, hi) = brick.region(model);
    let min_spacing = volume
        .spacing_mm
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    let st = brick.stored_start;
    let sd = brick.stored_dims();
    let (cs, ce) = (brick.core_start, brick.core_end);
    let lo_rel = [0, 1, 2].map(|k| lo[k] as f64 - centre[k]);
    let hi_rel = [0, 1, 2].map(|k| hi[k] as f64 - centre[k]);
    Some(kernels::MarchArgs {
        origin: [st[0] as i32, st[1] as i32, st[2] as i32, 0],
        dims: [sd[0] as i32, sd[1] as i32, sd[2] as i32, 0],
        lo: f4(lo_rel, 0.0),
        hi: f4(hi_rel, 0.0),
        d00,
        a00: f4(rel(a00_w), 0.0),
        dcol: f4(to_index.linear(acol), 0.0),
        drow: f4(to_index.linear(arow), 0.0),
        mx: f4(world.m[0], 0.0),
        my: f4(world.m[1], 0.0),
        mz: f4(world.m[2], 0.0),
        rect: [
            rect.row0 as i32,
            rect.col0 as i32,
            rect.rows as i32,
            rect.cols as i32,
        ],
        step_mm: (step_voxels as f64 * min_spacing) as f32,
        centre: f4(centre, 0.0),
        trange: [-1.0, t_det as f32, 0.0, 0.0],
        core_lo: [cs[0] as i32, cs[1] as i32, cs[2] as i32, 0],
        core_hi: [ce[0] as i32, ce[1] as i32, ce[2] as i32, 0],
    })
}

/// The detector pixels whose rays can cross the brick's region: the bounding box of its
/// projected corners, one pixel wider for rounding; the whole detector when a corner is not in
/// front of the source. None when the brick projects off the detector.
pub fn tile_rect(volume: &Volume, brick: &Brick, model: Model, view: &View) -> Option<TileRect> {
    let proj = &view.projection;
    let full = TileRect {
        row0: 0,
        col0: 0,
        rows: proj.rows,
        cols: proj.cols,
    };
    let (lo, hi) = brick.region(model);
    let (world, _) = view.index_transforms(volume)?;
    let (mut rmin, mut rmax, mut cmin, mut cmax) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for corner in 0..8 {
        let p = [0, 1, 2].map(|a| {
            if corner >> a & 1 == 1 {
                hi[a] as f64
            } else {
                lo[a] as f64
            }
        });
        match proj.project(world.apply(p)) {
            Some((r, c)) if r.is_finite() && c.is_finite() => {
                rmin = rmin.min(r);
                rmax = rmax.max(r);
                cmin = cmin.min(c);
                cmax = cmax.max(c);
            }
            _ => return Some(full),
        }
    }
    let r0 = (rmin - 1.0).floor().max(0.0);
    let c0 = (cmin - 1.0).floor().max(0.0);
    let r1 = (rmax + 1.0).ceil().min(proj.rows as f64 - 1.0);
    let c1 = (cmax + 1.0).ceil().min(proj.cols as f64 - 1.0);
    if r1 < r0 || c1 < c0 {
        return None;
    }
    Some(TileRect {
        row0: r0 as usize,
        col0: c0 as usize,
        rows: (r1 - r0) as usize + 1,
        cols: (c1 - c0) as usize + 1,
    })
}

impl RayMarch {
    /// Image sampling where the device has hardware for it; buffers otherwise.
    pub fn use_image(&self, device: Option<&DeviceInfo>, brick: &Brick) -> Result<bool, NodeError> {
        let Some(d) = device else { return Ok(false) };
        let dims = brick.stored_dims();
        let fits = d.image_support && (0..3).all(|a| dims[a] <= d.image3d_max[a]);
        match self.sampler {
            Sampler::Buffer => Ok(false),
            Sampler::Auto => Ok(fits && d.kind == DeviceKind::Gpu),
            Sampler::Image if fits => Ok(true),
            Sampler::Image => Err(NodeError::new(format!(
                "sampler Image: {} cannot hold a {dims:?} 3D image (max {:?}, image support {})",
                d.label(),
                d.image3d_max,
                d.image_support
            ))),
        }
    }

    fn record(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        let scene: &Scene = ctx.scene()?;
        let view: &View = ctx.view()?;
        let b: &Brick = ctx.part_info()?;
        let tile = ctx.output(0);
        let p = &view.projection;
        if p.rows * p.cols > scene.detector[0] * scene.detector[1] || p.cols > scene.detector[1] {
            return Err(NodeError::new(format!(
                "view detector {}x{} is larger than the session's {}x{}",
                p.rows, p.cols, scene.detector[0], scene.detector[1]
            )));
        }
        let Some(a) = march_args(&scene.volume, b, self.model, self.step_voxels, view) else {
            ctx.set_meta(
                tile,
                0,
                TileRect {
                    row0: 0,
                    col0: 0,
                    rows: 0,
                    cols: 0,
                },
            );
            return Ok(());
        };
        let rect = TileRect {
            row0: a.rect[0] as usize,
            col0: a.rect[1] as usize,
            rows: a.rect[2] as usize,
            cols: a.rect[3] as usize,
        };
        let image = self.use_image(ctx.device(), b)?;
        let volume = if image { ctx.scratch(0) } else { ctx.input(0) };
        let model = match self.model {
            Model::Nearest => "0",
            Model::Trilinear => "1",
            Model::Exact => "2",
        };
        ctx.launch(
            &kernels::MARCH,
            vec![
                ("MODEL", model.to_string()),
                ("SAMPLER", if image { "1" } else { "0" }.to_string()),
            ],
            vec![
                Arg::Read(volume),
                Arg::Write(tile),
                Arg::I32x4(a.origin),
                Arg::I32x4(a.dims),
                Arg::F32x4(a.lo),
                Arg::F32x4(a.hi),
                Arg::F32x4(a.d00),
                Arg::F32x4(a.a00),
                Arg::F32x4(a.dcol),
                Arg::F32x4(a.drow),
                Arg::F32x4(a.mx),
                Arg::F32x4(a.my),
                Arg::F32x4(a.mz),
                Arg::I32x4(a.rect),
                Arg::F32(a.step_mm),
                Arg::F32x4(a.centre),
                Arg::F32x4(a.trange),
                Arg::I32x4(a.core_lo),
                Arg::I32x4(a.core_hi),
            ],
            [rect.cols, rect.rows, 1],
            Some([16, 16, 1]),
        );
        ctx.set_meta(tile, rect.pixels() * 4, rect);
        Ok(())
    }
}
