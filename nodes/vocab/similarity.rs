//! `Similarity`: how alike the frame's image is to a target X-ray, measured where the image is
//! (kernels/similarity.cl), so only a few hundred floats cross to the host per candidate pose.
//!
//! A registration graph is a render graph with this node last (after `GlobalFilter`, or after
//! `Composite` when that is pruned):
//!
//! ```ron
//! "score": Similarity(metric: GradNcc),
//! ```
//!
//! The targets are not written in RON: a registration sets them ([`Similarity::targets`],
//! filled by `drr::register::DeviceScorer` from its `Registration`), one per view its frames
//! render, each with the view's projection, its mask and its metric at its detector's scale
//! (the detector pyramid's coarse targets are targets too). Setup uploads all of them once;
//! each view of a frame picks the target whose projection is the view's.
//!
//! A frame may hold a batch of views (a CMA-ES population, times each target's view: the
//! batched march renders them in one launch per brick, their images one after the other). The
//! node scores every view against its own target and writes the views' results one after the
//! other, `stride` floats apart; only those sums are downloaded.
//!
//! What the node yields per view ([`SimilarityMeta`] says where in its output):
//!
//! | metric | output | the host finishes ([`score`]) |
//! |---|---|---|
//! | `Ncc` | six moments per work-group | NCC from their sums (f64) |
//! | `GradNcc` | six moments per work-group for the x and for the y gradients | mean of the components' NCC |
//! | `Mncc(...)` | the moments, and each work-group's sum of patch NCC | `w NCC + (1 - w) mean patch NCC` |
//! | `Mi(...)` | the range's pairs per work-group, the joint histogram (bins x bins) | entropies, MI or NMI |
//!
//! With `residual: true` the output also holds the residual image, z(DRR) - z(target) on the
//! mask (each standardised by its mean and deviation there; 0 off the mask): where the two
//! disagree, for a person to look at ([`residual`]).
//!
//! The metrics match `drr::register::metric`'s f64 references (the tests hold them to it); the
//! image reaching this node must follow the targets' convention (bright where attenuation is
//! high: a line integral, not a transmission).

use std::sync::{Arc, OnceLock};

use drr_engine::{
    Arg, Describe, DescribeCtx, HostBytes, MemDesc, Node, NodeError, ParamProblem,
    PlacementRequest, Port, RecordCtx, Stage,
};
use serde::{Deserialize, Serialize};

use super::{Drr, IMAGE_IN, IMAGE_OUT, ImageKind, Meta, On, problem};
use crate::geometry::Projection;
use crate::kernels;
use crate::register::metric::{self, Metric, MetricError, Prepared};

/// Work-group size of the reductions (`WG` in similarity.cl).
pub const WG: usize = 128;
/// Pixels each work-item of `moments` takes, about: sets the number of groups.
const PIXELS_PER_ITEM: usize = 4;
/// At most this many work-groups per reduction (their partial sums are what crosses).
const MAX_GROUPS: usize = 256;
/// Pixels per work-group of the joint histogram, at least.
const HISTOGRAM_CHUNK: usize = 1024;
/// The most histogram bins on a device: its work-group holds bins^2 floats in local memory.
pub const MAX_DEVICE_BINS: usize = 64;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Similarity {
    /// The metric a registration over this graph uses (`drr register --metric` replaces it).
    pub metric: Metric,
    /// Also yield the residual image (see the module's doc).
    #[serde(default)]
    pub residual: bool,
    /// Where it runs: by default with its input, on the device that made the image.
    #[serde(default = "with_input")]
    pub on: On,
    /// The targets, set by a registration (never in RON).
    #[serde(skip)]
    pub targets: Targets,
}

fn with_input() -> On {
    On::Auto
}

impl Similarity {
    pub fn new(metric: Metric) -> Similarity {
        Similarity {
            metric,
            residual: false,
            on: with_input(),
            targets: Targets::default(),
        }
    }
}

/// One target as the node compares with it.
#[derive(Clone, Debug, PartialEq)]
pub struct SimilarityTarget {
    /// The view: a frame whose projection equals this one is compared with this target.
    pub projection: Projection,
    /// Row-major, `projection.rows x projection.cols`.
    pub image: Vec<f32>,
    /// Weights in [0, 1] (None: every pixel counts).
    pub mask: Option<Vec<f32>>,
    /// The metric at this target's detector scale.
    pub metric: Metric,
}

/// The node's targets and, made once, what setup uploads for them.
#[derive(Clone, Default)]
pub struct Targets(Arc<TargetsInner>);

#[derive(Default)]
struct TargetsInner {
    list: Vec<SimilarityTarget>,
    device: OnceLock<Result<DeviceData, String>>,
}

impl Targets {
    pub fn new(list: Vec<SimilarityTarget>) -> Targets {
        Targets(Arc::new(TargetsInner {
            list,
            device: OnceLock::new(),
        }))
    }
    pub fn list(&self) -> &[SimilarityTarget] {
        &self.0.list
    }
    /// The target a frame of `projection` is compared with.
    pub fn find(&self, projection: &Projection) -> Option<usize> {
        self.0.list.iter().position(|t| t.projection == *projection)
    }
    fn device(&self) -> Result<&DeviceData, NodeError> {
        self.0
            .device
            .get_or_init(|| DeviceData::new(&self.0.list))
            .as_ref()
            .map_err(|e| NodeError::new(e.clone()))
    }
}

impl PartialEq for Targets {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0) || self.0.list == other.0.list
    }
}

impl std::fmt::Debug for Targets {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Targets({} images)", self.0.list.len())
    }
}

/// Where a frame's results are in the node's output (offsets and counts in floats), and what
/// the host needs to finish the metric.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct OutputLayout {
    pub metric: Metric,
    /// Work-groups of `moments` (and of `masked_range`); the moments start at 0 (for
    /// `GradNcc`: x, then y at `6 moment_groups`).
    pub moment_groups: usize,
    /// `Mncc`: the patch sums' offset, groups and patch count.
    pub patch_at: usize,
    pub patch_groups: usize,
    pub patches: usize,
    /// `Mi`: the range pairs' offset (at 0, `moment_groups` of them) and the histogram's.
    pub hist_at: usize,
    pub bins: usize,
    /// `GradNcc`: which gradient components vary on the target (the others are left out).
    pub use_x: bool,
    pub use_y: bool,
    /// The intensity moments the residual is standardised by, and the residual image.
    pub residual_moments_at: Option<usize>,
    pub residual_at: Option<usize>,
    /// Floats the frame writes.
    pub len: usize,
}

/// What a frame's output holds: per view of the frame (in the batch's order), the target it
/// was compared with and where its results are.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SimilarityMeta {
    /// Floats from one view's results to the next.
    pub stride: usize,
    pub views: Vec<ScoredView>,
}

/// One view's results in a frame's output.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ScoredView {
    /// Index into the node's targets.
    pub target: usize,
    pub rows: usize,
    pub cols: usize,
    /// Where its results start in the output (floats); the layout's offsets count from here.
    pub at: usize,
    pub layout: OutputLayout,
}

/// A frame's similarity, finished on the host.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Score {
    /// Higher is more similar (as `drr::register::metric`).
    pub similarity: f64,
    /// Whether the image varies where the target's mask keeps pixels (false: the volume is
    /// out of view; for gradient NCC: no edges there).
    pub overlaps: bool,
}

/// One target's arrays in the setup buffer (offsets in floats) and its constants.
#[derive(Clone, Debug)]
struct TargetData {
    rows: usize,
    cols: usize,
    metric: Metric,
    target_at: usize,
    weight_at: usize,
    /// The target's weighted mean (its shift b0).
    b0: f32,
    /// GradNcc: the target's gradients and the eroded weights.
    gx_at: usize,
    gy_at: usize,
    eroded_at: usize,
    use_x: bool,
    use_y: bool,
    /// Mncc: the patch corners' offset (in the corners buffer), count, and eps_b.
    corners_at: usize,
    patches: usize,
    eps_b: f32,
    /// Mi: the target's bin coordinates.
    tbin_at: usize,
}

/// Everything setup uploads, and each target's layout.
#[derive(Clone, Debug)]
struct DeviceData {
    targets: Vec<TargetData>,
    data: Vec<f32>,
    corners: Vec<u32>,
}

fn moment_groups(n: usize) -> usize {
    n.div_ceil(WG * PIXELS_PER_ITEM).clamp(1, MAX_GROUPS)
}

fn patch_groups(patches: usize) -> usize {
    patches.div_ceil(WG).clamp(1, MAX_GROUPS)
}

fn histogram_chunk(n: usize) -> usize {
    HISTOGRAM_CHUNK.max(n.div_ceil(MAX_GROUPS))
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

impl DeviceData {
    fn new(list: &[SimilarityTarget]) -> Result<DeviceData, String> {
        let mut out = DeviceData {
            targets: Vec::with_capacity(list.len()),
            data: Vec::new(),
            corners: Vec::new(),
        };
        for (k, t) in list.iter().enumerate() {
            let fail = |e: MetricError| format!("Similarity: targets[{k}]: {e}");
            let (rows, cols) = (t.projection.rows, t.projection.cols);
            // The host reference's checks (size, finite, not constant, mask, parameters).
            Prepared::new(t.metric, &t.image, rows, cols, t.mask.as_deref()).map_err(fail)?;
            if let Metric::Mi { bins, .. } = t.metric {
                if bins > MAX_DEVICE_BINS {
                    return Err(format!(
                        "Similarity: targets[{k}]: {bins} histogram bins; on a device at most {MAX_DEVICE_BINS}"
                    ));
                }
            }
            let n = rows * cols;
            let w: Vec<f64> = match &t.mask {
                Some(m) => m.iter().map(|&v| v as f64).collect(),
                None => vec![1.0; n],
            };
            let b: Vec<f64> = t.image.iter().map(|&v| v as f64).collect();
            let total: f64 = w.iter().sum();
            let mean = b.iter().zip(&w).map(|(b, w)| b * w).sum::<f64>() / total;
            let mut push = |v: &[f32]| {
                let at = out.data.len();
                out.data.extend_from_slice(v);
                at
            };
            let target_at = push(&t.image);
            let weight_at = push(&f32s(&w));
            let mut d = TargetData {
                rows,
                cols,
                metric: t.metric,
                target_at,
                weight_at,
                b0: mean as f32,
                gx_at: 0,
                gy_at: 0,
                eroded_at: 0,
                use_x: false,
                use_y: false,
                corners_at: 0,
                patches: 0,
                eps_b: 0.0,
                tbin_at: 0,
            };
            match t.metric {
                Metric::Ncc => {}
                Metric::GradNcc => {
                    // From the f32 target, as the device's Sobel sees a DRR.
                    let (gx, gy) = metric::sobel(&b, rows, cols);
                    let eroded = metric::erode3(&w, rows, cols);
                    d.use_x = metric::constant_on(&gx, &eroded).is_none();
                    d.use_y = metric::constant_on(&gy, &eroded).is_none();
                    d.gx_at = push(&f32s(&gx));
                    d.gy_at = push(&f32s(&gy));
                    d.eroded_at = push(&f32s(&eroded));
                }
                Metric::Mncc {
                    patch_px,
                    stride_px,
                    ..
                } => {
                    let corners = metric::patch_corners(&w, rows, cols, patch_px, stride_px);
                    d.corners_at = out.corners.len();
                    d.patches = corners.len();
                    out.corners
                        .extend(corners.iter().map(|&(r, c)| (r * cols + c) as u32));
                    let var = b
                        .iter()
                        .zip(&w)
                        .map(|(b, w)| w * (b - mean).powi(2))
                        .sum::<f64>()
                        / total;
                    d.eps_b = (metric::PATCH_EPSILON * var) as f32;
                }
                Metric::Mi { bins, .. } => {
                    d.tbin_at = push(&f32s(&metric::bin_coordinates(&b, &w, bins)));
                }
            }
            out.targets.push(d);
        }
        Ok(out)
    }
}

impl DeviceData {
    /// Floats between two views' results in a batch frame's output: the longest layout.
    fn stride(&self, residual: bool) -> usize {
        self.targets
            .iter()
            .map(|t| t.layout(residual).len)
            .max()
            .unwrap_or(1)
    }
}

impl TargetData {
    fn layout(&self, residual: bool) -> OutputLayout {
        let n = self.rows * self.cols;
        let g = moment_groups(n);
        let mut l = OutputLayout {
            metric: self.metric,
            moment_groups: g,
            patch_at: 0,
            patch_groups: 0,
            patches: 0,
            hist_at: 0,
            bins: 0,
            use_x: self.use_x,
            use_y: self.use_y,
            residual_moments_at: None,
            residual_at: None,
            len: 0,
        };
        let mut intensity_moments = true;
        l.len = match self.metric {
            Metric::Ncc => 6 * g,
            Metric::GradNcc => {
                intensity_moments = false;
                12 * g
            }
            Metric::Mncc { .. } => {
                l.patch_at = 6 * g;
                l.patch_groups = patch_groups(self.patches);
                l.patches = self.patches;
                6 * g + l.patch_groups
            }
            Metric::Mi { bins, .. } => {
                intensity_moments = false;
                l.hist_at = 2 * g;
                l.bins = bins;
                2 * g + bins * bins
            }
        };
        if residual {
            let at = if intensity_moments {
                0
            } else {
                let at = l.len;
                l.len += 6 * g;
                at
            };
            l.residual_moments_at = Some(at);
            l.residual_at = Some(l.len);
            l.len += n;
        }
        l
    }

    /// MI's histogram bins (0 for the other metrics).
    fn bins(&self) -> usize {
        match self.metric {
            Metric::Mi { bins, .. } => bins * bins,
            _ => 0,
        }
    }

    fn histogram_groups(&self) -> usize {
        let n = self.rows * self.cols;
        n.div_ceil(histogram_chunk(n))
    }
}

impl Node for Similarity {
    type V = Drr;

    fn kind(&self) -> &'static str {
        "Similarity"
    }
    fn inputs(&self) -> &'static [Port] {
        IMAGE_IN
    }
    fn outputs(&self) -> &'static [Port] {
        IMAGE_OUT
    }
    fn check(&self) -> Vec<ParamProblem> {
        let mut out = Vec::new();
        match self.metric {
            Metric::Mncc {
                patch_px,
                stride_px,
                global_weight,
            } => {
                if patch_px < 2 {
                    out.push(problem(
                        "patch_px",
                        format!("{patch_px} must be at least 2"),
                    ));
                }
                if stride_px == 0 {
                    out.push(problem("stride_px", "must be at least 1"));
                }
                if !(global_weight.is_finite() && (0.0..=1.0).contains(&global_weight)) {
                    out.push(problem(
                        "global_weight",
                        format!("{global_weight} must be in [0, 1]"),
                    ));
                }
            }
            Metric::Mi { bins, .. } => {
                if !(4..=MAX_DEVICE_BINS).contains(&bins) {
                    out.push(problem(
                        "bins",
                        format!("{bins} must be in 4..={MAX_DEVICE_BINS} on a device"),
                    ));
                }
            }
            Metric::Ncc | Metric::GradNcc => {}
        }
        out
    }
    fn placement(&self) -> PlacementRequest {
        self.on.request()
    }
    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        let image = ctx.input(0)?;
        if self.targets.list().is_empty() {
            return Err(NodeError::new(
                "Similarity has no targets: a registration sets them (drr register, or \
                 drr::register::DeviceScorer); a graph ending in Similarity does not render images",
            ));
        }
        let device = self.targets.device()?;
        // A frame of `batch` views: their images one after the other, their results too.
        let batch = ctx.subject.batch.max(1);
        let pixels = image.bytes() / 4;
        for (k, t) in device.targets.iter().enumerate() {
            if t.rows * t.cols * batch > pixels {
                return Err(NodeError::new(format!(
                    "Similarity: {batch} views of targets[{k}] are {}x{} pixels each, more than \
                     the {pixels} pixels of the image reaching it",
                    t.rows, t.cols
                )));
            }
        }
        let stride = device.stride(self.residual);
        let per_view = |f: &dyn Fn(&TargetData) -> usize| {
            device.targets.iter().map(f).max().unwrap_or(1).max(1) * batch
        };
        let gradients = per_view(&|t| match t.metric {
            Metric::GradNcc => t.rows * t.cols,
            _ => 1,
        });
        let histograms = per_view(&|t| match t.metric {
            Metric::Mi { bins, .. } => t.histogram_groups() * bins * bins,
            _ => 1,
        });
        Ok(Describe {
            outputs: vec![(MemDesc::buffer_f32(stride * batch), Stage::Frame)],
            scratch: vec![
                ("targets", MemDesc::buffer_f32(device.data.len().max(1))),
                ("corners", MemDesc::buffer_f32(device.corners.len().max(1))),
                ("gx", MemDesc::buffer_f32(gradients)),
                ("gy", MemDesc::buffer_f32(gradients)),
                ("histograms", MemDesc::buffer_f32(histograms)),
            ],
            ..Describe::default()
        })
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let device = self.targets.device()?;
        ctx.upload(
            ctx.scratch(0),
            HostBytes::from_vec(bytemuck::cast_slice(&device.data).to_vec()),
        );
        if !device.corners.is_empty() {
            ctx.upload(
                ctx.scratch(1),
                HostBytes::from_vec(bytemuck::cast_slice(&device.corners).to_vec()),
            );
        }
        Ok(())
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let views = super::frame_views(ctx)?;
        let device = self.targets.device()?;
        let src = ctx.input(0);
        let meta = *ctx
            .meta(src)
            .and_then(Meta::image)
            .ok_or_else(|| NodeError::new("Similarity: its input carries no image shape"))?;
        let stride = device.stride(self.residual);
        let mut scored = Vec::with_capacity(views.len());
        for (v, view) in views.iter().enumerate() {
            let k = self.targets.find(&view.projection).ok_or_else(|| {
                NodeError::new(format!(
                    "Similarity: the frame's view {v} ({}x{} pixels) is none of the {} targets' \
                     views",
                    view.projection.rows,
                    view.projection.cols,
                    device.targets.len()
                ))
            })?;
            let t = &device.targets[k];
            if (meta.rows, meta.cols) != (t.rows, t.cols) {
                return Err(NodeError::new(format!(
                    "Similarity: the image is {}x{} pixels, targets[{k}] {}x{}",
                    meta.rows, meta.cols, t.rows, t.cols
                )));
            }
            let at = Offsets {
                image: v * t.rows * t.cols,
                out: v * stride,
                gradients: v * t.rows * t.cols,
                histograms: v * t.histogram_groups() * t.bins(),
            };
            let layout = t.layout(self.residual);
            record_view(ctx, t, &layout, at);
            scored.push(ScoredView {
                target: k,
                rows: t.rows,
                cols: t.cols,
                at: at.out,
                layout,
            });
        }
        let out = ctx.output(0);
        ctx.set_meta(
            out,
            stride * views.len() * 4,
            SimilarityMeta {
                stride,
                views: scored,
            },
        );
        Ok(())
    }
}

/// Where one view of a batch frame starts, in floats: its image (in the input), its results
/// (in the output) and its part of the gradient and histogram scratch.
#[derive(Clone, Copy)]
struct Offsets {
    image: usize,
    out: usize,
    gradients: usize,
    histograms: usize,
}

/// Launches one view's kernels: its image at `at.image`, its results at `at.out`.
fn record_view(ctx: &mut RecordCtx<'_, Drr>, t: &TargetData, layout: &OutputLayout, at: Offsets) {
    let src = ctx.input(0);
    let (data, out) = (ctx.scratch(0), ctx.output(0));
    let n = t.rows * t.cols;
    let g = layout.moment_groups;
    let base = at.out;
    let wg = vec![("WG", WG.to_string())];
    let u = |v: usize| Arg::U32(v as u32);
    // A kernel over the image `moving` beside the target and weights at `target_at` and
    // `weight_at` of `data` (its first four arguments), `groups` work-groups of WG.
    let pixelwise = |ctx: &mut RecordCtx<'_, Drr>,
                     kernel,
                     moving,
                     target_at: usize,
                     weight_at: usize,
                     rest: Vec<Arg>,
                     groups: usize| {
        let mut args = vec![
            Arg::Read(moving),
            Arg::Read(data),
            u(target_at),
            u(weight_at),
        ];
        args.extend(rest);
        ctx.launch(
            kernel,
            wg.clone(),
            args,
            [groups * WG, 1, 1],
            Some([WG, 1, 1]),
        )
    };
    let moments = |ctx: &mut RecordCtx<'_, Drr>,
                   moving,
                   moving_at: usize,
                   target_at: usize,
                   weight_at: usize,
                   shift: u32,
                   b0: f32,
                   out_at: usize| {
        let rest = vec![
            u(n),
            Arg::U32(shift),
            Arg::F32(b0),
            Arg::ReadWrite(out),
            u(base + out_at),
            u(moving_at),
        ];
        pixelwise(
            ctx,
            &kernels::MOMENTS,
            moving,
            target_at,
            weight_at,
            rest,
            g,
        )
    };
    match t.metric {
        Metric::Ncc => moments(ctx, src, at.image, t.target_at, t.weight_at, 1, t.b0, 0),
        Metric::GradNcc => {
            let (gx, gy) = (ctx.scratch(2), ctx.scratch(3));
            ctx.launch(
                &kernels::SOBEL,
                vec![],
                vec![
                    Arg::Read(src),
                    u(t.rows),
                    u(t.cols),
                    Arg::Write(gx),
                    Arg::Write(gy),
                    u(at.image),
                    u(at.gradients),
                ],
                [t.cols, t.rows, 1],
                None,
            );
            moments(ctx, gx, at.gradients, t.gx_at, t.eroded_at, 0, 0.0, 0);
            moments(ctx, gy, at.gradients, t.gy_at, t.eroded_at, 0, 0.0, 6 * g);
        }
        Metric::Mncc { patch_px, .. } => {
            moments(ctx, src, at.image, t.target_at, t.weight_at, 1, t.b0, 0);
            let corners = ctx.scratch(1);
            let rest = vec![
                u(t.cols),
                u(patch_px),
                Arg::Read(corners),
                u(t.corners_at),
                u(t.patches),
                Arg::F32(metric::PATCH_EPSILON as f32),
                Arg::F32(t.eps_b),
                u(base),
                u(g),
                Arg::ReadWrite(out),
                u(base + layout.patch_at),
                u(at.image),
            ];
            pixelwise(
                ctx,
                &kernels::PATCH_NCC,
                src,
                t.target_at,
                t.weight_at,
                rest,
                layout.patch_groups,
            );
        }
        Metric::Mi { bins, .. } => {
            ctx.launch(
                &kernels::MASKED_RANGE,
                wg.clone(),
                vec![
                    Arg::Read(src),
                    Arg::Read(data),
                    u(t.weight_at),
                    u(n),
                    Arg::ReadWrite(out),
                    u(base),
                    u(at.image),
                ],
                [g * WG, 1, 1],
                Some([WG, 1, 1]),
            );
            let partials = ctx.scratch(4);
            let groups = t.histogram_groups();
            ctx.launch(
                &kernels::JOINT_HISTOGRAM,
                vec![("BINS", bins.to_string())],
                vec![
                    Arg::Read(src),
                    Arg::Read(data),
                    u(t.tbin_at),
                    u(t.weight_at),
                    u(n),
                    u(histogram_chunk(n)),
                    Arg::Read(out),
                    u(base),
                    u(g),
                    Arg::Write(partials),
                    u(at.image),
                    u(at.histograms),
                ],
                [groups * bins, 1, 1],
                Some([bins, 1, 1]),
            );
            let cells = bins * bins;
            ctx.launch(
                &kernels::HIST_REDUCE,
                vec![],
                vec![
                    Arg::Read(partials),
                    u(groups),
                    u(cells),
                    Arg::ReadWrite(out),
                    u(base + layout.hist_at),
                    u(at.histograms),
                ],
                [cells, 1, 1],
                None,
            );
        }
    }
    if let (Some(m_at), Some(r_at)) = (layout.residual_moments_at, layout.residual_at) {
        if m_at != 0 {
            moments(ctx, src, at.image, t.target_at, t.weight_at, 1, t.b0, m_at);
        }
        let rest = vec![
            u(n),
            Arg::F32(t.b0),
            u(base + m_at),
            u(g),
            Arg::ReadWrite(out),
            u(base + r_at),
            u(at.image),
        ];
        let groups = n.div_ceil(WG);
        pixelwise(
            ctx,
            &kernels::RESIDUAL,
            src,
            t.target_at,
            t.weight_at,
            rest,
            groups,
        );
    }
}

/// The six weighted sums over the pixels, with a = moving - a0 and b = target - b0.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Moments {
    pub w: f64,
    pub a: f64,
    pub b: f64,
    pub aa: f64,
    pub bb: f64,
    pub ab: f64,
}

/// A variance below this fraction of its sum of squares is rounding: the image is constant.
const CONSTANT_FRACTION: f64 = 1e-6;

impl Moments {
    /// Adds the work-groups' partial sums (6 floats each) in f64.
    pub fn from_partials(partials: &[f32]) -> Moments {
        let mut s = [0f64; 6];
        for group in partials.chunks_exact(6) {
            for k in 0..6 {
                s[k] += group[k] as f64;
            }
        }
        Moments {
            w: s[0],
            a: s[1],
            b: s[2],
            aa: s[3],
            bb: s[4],
            ab: s[5],
        }
    }

    /// The moving image's weighted sum of squared deviations (shift-invariant).
    pub fn var_a(&self) -> f64 {
        if self.w > 0.0 {
            self.aa - self.a * self.a / self.w
        } else {
            0.0
        }
    }

    fn var_b(&self) -> f64 {
        if self.w > 0.0 {
            self.bb - self.b * self.b / self.w
        } else {
            0.0
        }
    }

    /// Whether the moving image is constant where the weights keep it (to f32 rounding).
    pub fn moving_is_constant(&self) -> bool {
        self.var_a() <= CONSTANT_FRACTION * self.aa
    }

    /// The weighted NCC (shift-invariant); None when either image is constant.
    pub fn ncc(&self) -> Option<f64> {
        let (va, vb) = (self.var_a(), self.var_b());
        if self.moving_is_constant() || vb <= CONSTANT_FRACTION * self.bb {
            return None;
        }
        let cov = self.ab - self.a * self.b / self.w;
        Some((cov / (va * vb).sqrt()).clamp(-1.0, 1.0))
    }
}

/// The similarity of one view of a frame (`out`: the frame's floats, as [`SimilarityMeta`]
/// lays them).
pub fn score(view: &ScoredView, out: &[f32]) -> Result<Score, String> {
    let l = &view.layout;
    let Some(out) = out.get(view.at..view.at + l.len) else {
        return Err(format!(
            "the similarity output holds {} floats, its view's layout {} from {}",
            out.len(),
            l.len,
            view.at
        ));
    };
    let g = l.moment_groups;
    let used = match (l.residual_moments_at, l.residual_at) {
        (_, Some(r)) => r,
        _ => l.len,
    };
    if let Some(i) = out[..used].iter().position(|v| !v.is_finite()) {
        return Err(format!(
            "the rendered DRR's similarity sums are not finite ({} at {i}): the image has a \
             NaN or infinite pixel",
            out[i]
        ));
    }
    let moments = |at: usize| Moments::from_partials(&out[at..at + 6 * g]);
    Ok(match l.metric {
        Metric::Ncc => {
            let m = moments(0);
            Score {
                similarity: m.ncc().unwrap_or(0.0),
                overlaps: !m.moving_is_constant(),
            }
        }
        Metric::GradNcc => {
            let (x, y) = (moments(0), moments(6 * g));
            let mut sum = 0.0;
            if l.use_x {
                sum += x.ncc().unwrap_or(0.0);
            }
            if l.use_y {
                sum += y.ncc().unwrap_or(0.0);
            }
            Score {
                similarity: sum / (l.use_x as u8 + l.use_y as u8).max(1) as f64,
                overlaps: !(x.moving_is_constant() && y.moving_is_constant()),
            }
        }
        Metric::Mncc { global_weight, .. } => {
            let m = moments(0);
            let sum: f64 = out[l.patch_at..l.patch_at + l.patch_groups]
                .iter()
                .map(|&v| v as f64)
                .sum();
            let patches = if l.patches == 0 {
                0.0
            } else {
                sum / l.patches as f64
            };
            Score {
                similarity: global_weight * m.ncc().unwrap_or(0.0)
                    + (1.0 - global_weight) * patches,
                overlaps: !m.moving_is_constant(),
            }
        }
        Metric::Mi { bins, normalized } => {
            let (lo, hi) = out[..2 * g]
                .chunks_exact(2)
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), p| {
                    (a.min(p[0]), b.max(p[1]))
                });
            let mut h: Vec<f64> = out[l.hist_at..l.hist_at + bins * bins]
                .iter()
                .map(|&v| v as f64)
                .collect();
            let total: f64 = h.iter().sum();
            if total > 0.0 {
                h.iter_mut().for_each(|v| *v /= total);
            }
            let (ha, hb, hab) = metric::entropies(&h, bins);
            let similarity = if normalized {
                if hab > 0.0 { (ha + hb) / hab } else { 1.0 }
            } else {
                (ha + hb - hab).max(0.0)
            };
            Score {
                similarity,
                overlaps: lo < hi,
            }
        }
    })
}

/// The residual image of one view of a frame, when the node was asked for it.
pub fn residual(view: &ScoredView, out: &[f32]) -> Option<crate::render::Image> {
    let at = view.at + view.layout.residual_at?;
    let n = view.rows * view.cols;
    Some(crate::render::Image {
        rows: view.rows,
        cols: view.cols,
        kind: ImageKind::Other,
        window: None,
        data: out.get(at..at + n)?.to_vec(),
    })
}
