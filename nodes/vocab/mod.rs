//! The DRR vocabulary: the nodes a pipeline graph is written in, as RON reads them.
//!
//! `Decompose` splits the volume into bricks, `PreFilter` runs per brick once per volume,
//! `RayMarch` renders a brick into its tile each frame, `PostFilter` runs per tile,
//! `Composite` adds the tiles (line integrals are sums) and `GlobalFilter` finishes the image.
//! A registration graph ends in `Similarity`, which compares the image with a target X-ray.
//!
//! [`Drr`] names the vocabulary's types for the engine: each part is a [`BrickPart`], and what
//! a node says about a resource it wrote (a tile's rectangle, an image's shape...) is a
//! [`Meta`].

mod composite;
mod decompose;
mod filters;
pub mod guard;
mod march;
mod march_materials;
mod meta;
mod occupancy;
mod physics;
pub mod similarity;
mod storage;
mod stored;

use std::sync::Arc;

use drr_engine::node::{DeviceSelector, PlacementRequest, Split};
use drr_engine::record::{AfterFrameCtx, AfterSetupCtx};
use drr_engine::{
    Describe, DescribeCtx, DeviceKind, Node, NodeError, ParamProblem, Port, PortKind, RecordCtx,
    SplitCtx, Vocabulary, port,
};
use serde::{Deserialize, Serialize};

pub use composite::Composite;
pub use decompose::{Axis, Decompose, Policy};
pub use filters::{GlobalFilter, GlobalOp, PostFilter, PostOp, PreFilter, PreOp};
pub use march::{Accumulator, RayMarch, Sampler, march_args, tile_rect};
pub use march_materials::MarchMaterials;
pub use meta::Meta;
pub use occupancy::{OCC_SHIFT, Occupancy, Solid};
pub use physics::{DensityCurve, DetectorResponse, PolyOutput, Polychromatic, ScatterFrom};
pub use similarity::{Similarity, SimilarityTarget};
pub use storage::Storage;
pub use stored::{HostConversion, HostStored, convert_on_host};

use crate::brick::BrickPart;
use crate::geometry::{Affine, Projection};
use crate::volume::{Grid, Volume};

/// The DRR vocabulary's types (see [`drr_engine::Vocabulary`]): sessions are loaded with a
/// [`Subject`] and render a [`ViewBatch`] each frame (one view, or several marched together);
/// each part is a brick ([`BrickPart`]), and nodes describe what they wrote with a [`Meta`].
#[derive(Clone, Copy, Debug)]
pub struct Drr;

impl Vocabulary for Drr {
    type Subject = Subject;
    type View = ViewBatch;
    type Part = BrickPart;
    type Meta = Meta;
}

/// What a session renders, fixed for its life: the volume, and the largest detector and batch
/// its frames will use. (A scene file, [`crate::scene`], says what to render in a user's terms;
/// its volume and views become a subject and views.)
pub struct Subject {
    pub volume: Arc<Volume>,
    /// Detector (rows, cols) that tiles and images are sized for.
    pub detector: [usize; 2],
    /// The most views one frame renders ([`ViewBatch`]); tiles and images hold that many.
    pub batch: usize,
}

/// What one frame is rendered for: the detector and source, and where the volume is in the
/// world. (Only this is a view; a part as a node downstream sees it is a
/// [`drr_engine::RevisedPart`] of a [`BrickPart`].)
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
        self.grid_transforms(&volume.grid())
    }

    /// As [`View::index_transforms`], for the indices of `grid`.
    pub fn grid_transforms(&self, grid: &Grid) -> Option<(Affine, Affine)> {
        let world = grid.world_from_index().then(&self.world_from_volume);
        Some((world, world.inverse()?))
    }
}

/// The views one frame renders: each brick marches them all in one launch (nearby poses then
/// share the volume's cache lines), and the frame's output holds their images one after the
/// other. Every view has the same detector size; a single view is a batch of one.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewBatch {
    pub views: Vec<View>,
}

impl From<View> for ViewBatch {
    fn from(v: View) -> ViewBatch {
        ViewBatch { views: vec![v] }
    }
}

/// The views a frame renders (at least one, all of one detector size, at most the subject's
/// batch).
pub(crate) fn frame_views<'a>(ctx: &RecordCtx<'a, Drr>) -> Result<&'a [View], NodeError> {
    let views = ctx.view()?.views.as_slice();
    let subject = ctx.subject();
    let Some(first) = views.first() else {
        return Err(NodeError::new("a batch of no views"));
    };
    let size = (first.projection.rows, first.projection.cols);
    if views
        .iter()
        .any(|v| (v.projection.rows, v.projection.cols) != size)
    {
        return Err(NodeError::new(
            "the views of a batch must share one detector size",
        ));
    }
    if views.len() > subject.batch {
        return Err(NodeError::new(format!(
            "a batch of {} views; the session holds {} per frame",
            views.len(),
            subject.batch
        )));
    }
    Ok(views)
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
    pub const EMPTY: TileRect = TileRect {
        row0: 0,
        col0: 0,
        rows: 0,
        cols: 0,
    };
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

/// Where a whole-image node runs.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum On {
    /// The host, with the Rust reference kernels (the paper composites on the CPU).
    #[default]
    Host,
    /// With its inputs: on the device that made more of them than any other place (the rest
    /// are staged to it), else on the host. (Composite's default: the tiles are added where
    /// most are made and only the image crosses to the host.)
    Auto,
    /// The first device of this type (`Gpu`, `Cpu`).
    Kind(DeviceKind),
    /// The device with this index in `drr devices`.
    Index(usize),
    /// The first device whose name contains this text.
    Name(String),
}

impl On {
    pub(crate) fn request(&self) -> PlacementRequest {
        match self {
            On::Auto => PlacementRequest::WithInputs,
            On::Host => PlacementRequest::Host,
            On::Kind(k) => PlacementRequest::Device(DeviceSelector::Kind(*k)),
            On::Index(i) => PlacementRequest::Device(DeviceSelector::Index(*i)),
            On::Name(n) => PlacementRequest::Device(DeviceSelector::Name(n.clone())),
        }
    }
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
    Similarity(Similarity),
    Polychromatic(Polychromatic),
}

impl DrrNode {
    /// Whether this node renders a [`ViewBatch`] in one frame. Filters that look at an image or
    /// tile as a whole (blurs, windows set by the image's own range) take one view a frame.
    pub fn batches(&self) -> bool {
        match self {
            DrrNode::PostFilter(f) => f.batches(),
            DrrNode::GlobalFilter(f) => f.batches(),
            // The polychromatic sum is checked one image at a time.
            DrrNode::Polychromatic(_) => false,
            _ => true,
        }
    }

    fn inner(&self) -> &dyn Node<V = Drr> {
        match self {
            DrrNode::Decompose(n) => n,
            DrrNode::PreFilter(n) => n,
            DrrNode::RayMarch(n) => n,
            DrrNode::PostFilter(n) => n,
            DrrNode::Composite(n) => n,
            DrrNode::GlobalFilter(n) => n,
            DrrNode::Similarity(n) => n,
            DrrNode::Polychromatic(n) => n,
        }
    }
}

// Every method delegates: the engine sees one node type, each kind keeps its own code.
impl Node for DrrNode {
    type V = Drr;

    fn kind(&self) -> &'static str {
        self.inner().kind()
    }
    fn inputs(&self) -> &'static [Port] {
        self.inner().inputs()
    }
    fn outputs(&self) -> &'static [Port] {
        self.inner().outputs()
    }
    fn check(&self) -> Vec<ParamProblem> {
        self.inner().check()
    }
    fn is_noop(&self) -> bool {
        self.inner().is_noop()
    }
    fn placement(&self) -> PlacementRequest {
        self.inner().placement()
    }
    fn halo(&self) -> usize {
        self.inner().halo()
    }
    fn alignment(&self) -> usize {
        self.inner().alignment()
    }
    fn split(&self, ctx: &SplitCtx<'_, Drr>) -> Result<Split<Drr>, NodeError> {
        self.inner().split(ctx)
    }
    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        self.inner().describe(ctx)
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        self.inner().record_setup(ctx)
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        self.inner().record_frame(ctx)
    }
    fn after_setup(&self, ctx: &mut AfterSetupCtx<'_, Drr>) -> Result<(), NodeError> {
        self.inner().after_setup(ctx)
    }
    fn after_frame(&self, ctx: &AfterFrameCtx<'_, Drr>) -> Result<(), NodeError> {
        self.inner().after_frame(ctx)
    }
}

// Ports shared by the nodes.
pub(crate) const BRICKS_OUT: &[Port] = &[port("bricks", PortKind::Brick)];
pub(crate) const BRICK_IN: &[Port] = &[port("brick", PortKind::Brick)];
pub(crate) const BRICK_OUT: &[Port] = &[port("brick", PortKind::Brick)];
pub(crate) const TILE_IN: &[Port] = &[port("tile", PortKind::Tile)];
pub(crate) const TILE_OUT: &[Port] = &[port("tile", PortKind::Tile)];
pub(crate) const TILES_IN: &[Port] = &[port("tiles", PortKind::Tile)];
pub(crate) const IMAGE_IN: &[Port] = &[port("image", PortKind::Image)];
pub(crate) const IMAGE_OUT: &[Port] = &[port("image", PortKind::Image)];

pub(crate) fn problem(field: &'static str, message: impl Into<String>) -> ParamProblem {
    ParamProblem {
        field,
        message: message.into(),
    }
}

pub(crate) fn finite(field: &'static str, v: f32, out: &mut Vec<ParamProblem>) {
    if !v.is_finite() {
        out.push(problem(field, format!("{v} is not a finite number")));
    }
}

/// Launch size for element-wise kernels.
pub(crate) fn linear_global(n: usize) -> [usize; 3] {
    [n.max(1), 1, 1]
}
