//! `RayMarch`: renders a brick into the detector rectangle it can reach, every frame.
//!
//! At setup it fills a 3D image on devices with texture hardware and builds an occupancy grid:
//! the largest |value| in each 8^3 block of the brick (with the one-voxel apron interpolation
//! reads). Rays skip empty blocks, and a brick with no occupied block is not rendered at all.
//! With `materials` the brick holds HU and the march integrates M materials' densities into M
//! planes in one pass (see march_materials.rs).

use drr_engine::record::AfterSetupCtx;
use drr_engine::{
    Arg, Describe, DescribeCtx, DeviceInfo, DeviceKind, HostBytes, MemDesc, Node, NodeError,
    ParamProblem, Port, RecordCtx, Stage,
};
use serde::{Deserialize, Serialize};

use super::guard::{TileWitnesses, WITNESSES_PER_TILE, tile_bound, witnesses};
use super::march_materials::{self, MarchMaterials};
use super::occupancy::{OCC_SHIFT, Occupancy, Solid, blocks};
use super::storage::Storage;
use super::{BRICK_IN, Drr, Meta, TILE_OUT, TileRect, View, frame_views, problem};
use crate::brick::{Brick, BrickPart, Model};
use crate::geometry::{Source, Vec3, add, dot, scale, sub};
use crate::kernels::{self, MarchView};
use crate::volume::Grid;

// `pick` (guard.cl) takes a tile's witness pixels as one int4.
const _: () = assert!(WITNESSES_PER_TILE == 4);

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Sampler {
    /// 3D images on GPUs, buffers on CPUs (whose image sampling is emulated in software).
    #[default]
    Auto,
    Buffer,
    Image,
}

/// How a ray adds up its samples (march.cl's ACC_DOUBLE).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Accumulator {
    /// `Double` on CPU devices with fp64 (one dependent add per sample instead of Kahan's four;
    /// on the buffer path they march eight pixels in SIMD lanes), `Kahan` elsewhere.
    #[default]
    Auto,
    /// Float64 sums; the device must support fp64.
    Double,
    /// Kahan-compensated float32 sums (the GPUs' path; on a CPU, to test it there).
    Kahan,
}

fn half() -> f32 {
    0.5
}

fn trilinear() -> Model {
    Model::Trilinear
}

const SAMPLES_PER_LOOKUP: u32 = 16;
const SEGMENTS: u32 = 8;

fn samples_per_lookup() -> u32 {
    SAMPLES_PER_LOOKUP
}

fn segments() -> u32 {
    SEGMENTS
}

/// Renders a brick into its tile each frame. In RON, every field may be left out:
///
/// ```ron
/// RayMarch(model: Trilinear, step_voxels: 0.5, sampler: Auto, storage: F32,
///          accumulator: Auto, samples_per_lookup: 16, segments: 8)
/// ```
///
/// and `materials: (upper_hu: [-800, 350], density: Schneider)` (none by default) makes it the
/// one-pass material march of march_materials.rs.
///
/// `accumulator`, `samples_per_lookup` and `segments` tune the kernel (the last two only on the
/// image path, where GPUs sample 3D images); a plan prints those set to other than their
/// defaults beside each march instance.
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
    #[serde(default)]
    pub storage: Storage,
    /// How a ray adds up its samples.
    #[serde(default)]
    pub accumulator: Accumulator,
    /// Image path: samples read per occupancy look-up (march.cl's GROUP), 1 to 64; the reads of
    /// a group are issued together.
    #[serde(default = "samples_per_lookup")]
    pub samples_per_lookup: u32,
    /// Image path, sampled models: work items per ray (march.cl's SEGMENTS), 1, 2, 4, 8 or 16,
    /// each taking a stretch of the ray. The exact walk takes a ray whole.
    #[serde(default = "segments")]
    pub segments: u32,
    /// Materials from HU, all integrated in this one march into one plane each (see
    /// march_materials.rs); None: the brick's values, one plane.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub materials: Option<MarchMaterials>,
    /// Set by [`super::convert_on_host`] (never in a graph file): the input brick is stored
    /// already, its grids arrive with it.
    #[serde(skip)]
    pub host_stored: bool,
}

impl Default for RayMarch {
    fn default() -> RayMarch {
        RayMarch {
            model: trilinear(),
            step_voxels: half(),
            sampler: Sampler::default(),
            storage: Storage::default(),
            accumulator: Accumulator::default(),
            samples_per_lookup: SAMPLES_PER_LOOKUP,
            segments: SEGMENTS,
            materials: None,
            host_stored: false,
        }
    }
}

/// The march kernel's arguments for one brick's `region` (global index coordinates: the
/// brick's [`Brick::region`] or less) and view, and the detector rectangle the region can
/// reach (None: it misses the detector). Computed in f64: positions relative to the grid
/// centre, each ray anchored where it crosses a virtual detector through the centre (see
/// kernels/march.cl).
pub fn march_args(
    grid: &Grid,
    brick: &Brick,
    (lo, hi): ([f32; 3], [f32; 3]),
    step_voxels: f32,
    view: &View,
) -> Option<kernels::MarchArgs> {
    let proj = &view.projection;
    let (world, to_index) = view.grid_transforms(grid)?;
    let rect = region_rect(grid, (lo, hi), view)?;
    let vd = grid.dims;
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
            let reach = lambda.abs() + grid.diagonal_mm() + 1.0;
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
    let st = brick.stored_start;
    let sd = brick.stored_dims();
    let (cs, ce) = (brick.core_start, brick.core_end);
    let nb = blocks(sd);
    let i4 = |v: [usize; 3], w: i32| [v[0] as i32, v[1] as i32, v[2] as i32, w];
    Some(kernels::MarchArgs {
        origin: i4(st, 0),
        dims: i4(sd, 0),
        lo: f4([0, 1, 2].map(|k| lo[k] as f64 - centre[k]), 0.0),
        hi: f4([0, 1, 2].map(|k| hi[k] as f64 - centre[k]), 0.0),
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
        step_mm: (step_voxels as f64 * grid.min_spacing_mm()) as f32,
        centre: f4(centre, 0.0),
        // Anchors farther from the centre than the volume's diagonal move nearer (reanchor).
        trange: [
            -1.0,
            t_det as f32,
            vd.iter().map(|&n| (n * n) as f32).sum(),
            0.0,
        ],
        core_lo: i4(cs, 0),
        core_hi: i4(ce, 0),
        blocks: i4(nb, OCC_SHIFT as i32),
    })
}

/// The detector pixels whose rays can cross the brick's region: the bounding box of its
/// projected corners, one pixel wider for rounding; the whole detector when a corner is not in
/// front of the source. None when the brick projects off the detector.
pub fn tile_rect(grid: &Grid, brick: &Brick, model: Model, view: &View) -> Option<TileRect> {
    region_rect(grid, brick.region(model), view)
}

/// As [`tile_rect`], for the region [lo, hi) (global index coordinates).
fn region_rect(grid: &Grid, (lo, hi): ([f32; 3], [f32; 3]), view: &View) -> Option<TileRect> {
    let proj = &view.projection;
    let full = TileRect {
        row0: 0,
        col0: 0,
        rows: proj.rows,
        cols: proj.cols,
    };
    let (world, _) = view.grid_transforms(grid)?;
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

/// A march instance's scratch resources, and where the optional ones are.
struct ScratchLayout {
    descs: Vec<(&'static str, MemDesc)>,
    /// The converted (16-bit) brick and the 3D image, when used.
    stored: Option<usize>,
    image: Option<usize>,
}

// Scratch indices (see `RayMarch::scratch`): the occupancy grid, the int16 scale, the distance
// passes' intermediates, the frame's rays; then, when not streaming, each block's smallest value
// and a tile's witness values.
const OCC: usize = 0;
const QSCALE: usize = 1;
const VIEWS: usize = 4;
const BLOCK_MIN: usize = 5;
const WITNESS_VALUES: usize = 6;
// Host scratch: the qscale buffer as setup left it (a material march's base_hu).
const HOST_QSCALE: usize = 3;

impl RayMarch {
    /// Image sampling where the device has hardware for it; buffers otherwise (and always when
    /// streaming, where slots are reused by bricks of different sizes).
    pub fn use_image(
        &self,
        device: Option<&DeviceInfo>,
        brick: &Brick,
        streaming: bool,
    ) -> Result<bool, NodeError> {
        let Some(d) = device else { return Ok(false) };
        let dims = brick.stored_dims();
        // PoCL 3.1 reads garbage from one-channel half images.
        let pocl_half =
            self.storage == Storage::F16 && d.platform.contains("Portable Computing Language");
        let fits = d.image_support && (0..3).all(|a| dims[a] <= d.image3d_max[a]) && !pocl_half;
        match self.sampler {
            Sampler::Buffer => Ok(false),
            Sampler::Auto => Ok(fits && d.kind == DeviceKind::Gpu && !streaming),
            Sampler::Image if streaming => Err(NodeError::new(
                "sampler Image cannot be used while streaming bricks; use Auto or Buffer",
            )),
            Sampler::Image if fits => Ok(true),
            Sampler::Image => Err(NodeError::new(format!(
                "sampler Image: {} cannot hold a {dims:?} 3D image (max {:?}, image support {})",
                d.label(),
                d.image3d_max,
                d.image_support
            ))),
        }
    }

    /// Scratch resources: occupancy, the int16 scale, then (if used) the converted brick and the
    /// image, with their indices.
    fn scratch(
        &self,
        device: Option<&DeviceInfo>,
        b: &Brick,
        streaming: bool,
        batch: usize,
    ) -> Result<ScratchLayout, NodeError> {
        let nb = blocks(b.stored_dims());
        let n: usize = nb.iter().product();
        let mut v = vec![
            ("occupancy", MemDesc::buffer_f32(n)),
            // The int16 scale, and a material march's base_hu.
            ("qscale", MemDesc::buffer_f32(2)),
            // The distance passes' intermediates (see occ_distance in march.cl).
            ("distance_x", MemDesc::buffer_f32(n)),
            ("distance_xy", MemDesc::buffer_f32(n)),
            // Each view's rays (march.cl's `views`), uploaded every frame.
            (
                "views",
                MemDesc::buffer_f32(batch.max(1) * MarchView::FLOATS),
            ),
        ];
        if !streaming {
            // Each block's smallest value, for the guard against silent zeros; the witness
            // pixels of a tile that is not copied to the host.
            v.push(("block_min", MemDesc::buffer_f32(n)));
            v.push(("witness_values", MemDesc::buffer_f32(WITNESSES_PER_TILE)));
        }
        // A material march stores its brick less base_hu, in any storage; a brick stored on the
        // host arrives stored.
        let stored = ((self.storage != Storage::F32 || self.materials.is_some())
            && !self.host_stored)
            .then(|| {
                v.push((
                    "stored",
                    MemDesc::Buffer {
                        bytes: b.stored_voxels() * self.storage.bytes(),
                    },
                ));
                v.len() - 1
            });
        let image = self.use_image(device, b, streaming)?.then(|| {
            v.push((
                "volume",
                MemDesc::Image3d {
                    dims: b.stored_dims(),
                    format: self.storage.image_format(),
                },
            ));
            v.len() - 1
        });
        Ok(ScratchLayout {
            descs: v,
            stored,
            image,
        })
    }

    /// The tile's planes: one per material, or one.
    fn channels(&self) -> usize {
        self.materials.as_ref().map_or(1, MarchMaterials::channels)
    }

    /// The HU a material march's brick is stored relative to (see march_materials.rs); 0
    /// without materials.
    fn base_hu(&self, volume: &crate::volume::Volume) -> f32 {
        if self.materials.is_some() {
            march_materials::base_hu(volume)
        } else {
            0.0
        }
    }

    /// Setup of a brick stored on the host (see stored.rs): its occupancy grid, block minima
    /// and int16 scale come with it, and only the distance passes (and an image) remain.
    fn record_setup_host_stored(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let src = ctx.input(0);
        let stored = ctx
            .meta(src)
            .and_then(Meta::host_stored)
            .cloned()
            .ok_or_else(|| NodeError::new("the brick came without its host-stored grids"))?;
        let b = &ctx.part_info()?.brick;
        let nb = blocks(b.stored_dims());
        let floats = |v: &[f32]| HostBytes::from_vec(bytemuck::cast_slice(v).to_vec());
        let occ = ctx.scratch(OCC);
        ctx.upload(occ, floats(&stored.occupancy));
        ctx.upload(ctx.scratch(QSCALE), floats(&[stored.scale]));
        occupancy_distances(ctx, nb);
        let nblocks: usize = nb.iter().product();
        if !ctx.streaming() {
            ctx.copy(occ, ctx.host_scratch(0), nblocks * 4);
            ctx.upload(ctx.scratch(BLOCK_MIN), floats(&stored.block_min));
            ctx.copy(ctx.scratch(BLOCK_MIN), ctx.host_scratch(1), nblocks * 4);
        }
        let layout = self.scratch(ctx.device(), b, ctx.streaming(), ctx.subject().batch)?;
        if let Some(k) = layout.image {
            ctx.copy(
                src,
                ctx.scratch(k),
                b.stored_voxels() * self.storage.bytes(),
            );
        }
        Ok(())
    }

    /// Whether this march sums in float64 on `device` (see [`Accumulator`]).
    fn double_accumulator(&self, device: Option<&DeviceInfo>) -> Result<bool, NodeError> {
        let fp64 = device.is_some_and(|d| d.fp64);
        match self.accumulator {
            Accumulator::Auto => Ok(fp64 && device.is_some_and(|d| d.kind == DeviceKind::Cpu)),
            Accumulator::Kahan => Ok(false),
            Accumulator::Double if fp64 => Ok(true),
            Accumulator::Double => Err(NodeError::new(format!(
                "accumulator Double needs fp64, which {} lacks; use Auto or Kahan",
                device.map_or("the host".into(), |d| d.label())
            ))),
        }
    }

    /// The kernel settings that depart from their defaults, for the printed plan.
    fn settings_note(&self) -> Option<String> {
        let mut set = Vec::new();
        if self.accumulator != Accumulator::Auto {
            set.push(format!("accumulator: {:?}", self.accumulator));
        }
        if self.samples_per_lookup != SAMPLES_PER_LOOKUP {
            set.push(format!("samples_per_lookup: {}", self.samples_per_lookup));
        }
        if self.segments != SEGMENTS {
            set.push(format!("segments: {}", self.segments));
        }
        (!set.is_empty()).then(|| set.join(", "))
    }

    fn model_define(&self) -> &'static str {
        match self.model {
            Model::Nearest => "0",
            Model::Trilinear => "1",
            Model::Exact => "2",
        }
    }
}

impl Node for RayMarch {
    type V = Drr;

    fn kind(&self) -> &'static str {
        "RayMarch"
    }
    fn inputs(&self) -> &'static [Port] {
        BRICK_IN
    }
    fn outputs(&self) -> &'static [Port] {
        TILE_OUT
    }

    fn check(&self) -> Vec<ParamProblem> {
        let mut out = Vec::new();
        if !(self.step_voxels.is_finite() && self.step_voxels > 0.0) {
            out.push(problem(
                "step_voxels",
                format!("{} must be greater than 0", self.step_voxels),
            ));
        } else if self.step_voxels > 100.0 {
            out.push(problem(
                "step_voxels",
                format!(
                    "{} voxels skips nearly everything; use at most 100",
                    self.step_voxels
                ),
            ));
        }
        if !(1..=64).contains(&self.samples_per_lookup) {
            out.push(problem(
                "samples_per_lookup",
                format!("{} must be 1 to 64", self.samples_per_lookup),
            ));
        }
        if ![1, 2, 4, 8, 16].contains(&self.segments) {
            out.push(problem(
                "segments",
                format!("{} must be 1, 2, 4, 8 or 16", self.segments),
            ));
        }
        if let Some(m) = &self.materials {
            m.check(&mut out);
        }
        out
    }

    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        let [rows, cols] = ctx.subject.detector;
        let b = &ctx.part_info()?.brick;
        let nb = blocks(b.stored_dims());
        let occ = MemDesc::buffer_f32(nb.iter().product());
        let layout = self.scratch(ctx.device, b, ctx.streaming, ctx.subject.batch)?;
        self.double_accumulator(ctx.device)?;
        // With an image or a converted copy, the float brick is only read during setup.
        let converted = layout.image.is_some() || layout.stored.is_some();
        Ok(Describe {
            // A batch's tiles one after the other.
            outputs: vec![(
                MemDesc::buffer_f32(rows * cols * ctx.subject.batch.max(1) * self.channels()),
                Stage::Frame,
            )],
            scratch: layout.descs,
            host_scratch: if ctx.streaming {
                vec![]
            } else {
                vec![
                    ("occupancy", occ),
                    ("block_min", occ),
                    ("witness_values", MemDesc::buffer_f32(WITNESSES_PER_TILE)),
                    ("qscale", MemDesc::buffer_f32(2)),
                ]
            },
            setup_only_inputs: if converted { vec![0] } else { vec![] },
            note: self.settings_note(),
            ..Describe::default()
        })
    }

    fn record_setup(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        if self.host_stored {
            return self.record_setup_host_stored(ctx);
        }
        let b = &ctx.part_info()?.brick;
        let src = ctx.input(0);
        let dims = b.stored_dims();
        let nb = blocks(dims);
        let i4 = |v: [usize; 3], w: i32| [v[0] as i32, v[1] as i32, v[2] as i32, w];
        // A material march's values are HU less base_hu (its air reads 0): the occupancy and
        // the stored brick are of those; qscale[1] tells the march base_hu.
        let base_hu = self.base_hu(&ctx.subject().volume);
        if self.materials.is_some() {
            let q = [0f32, base_hu];
            ctx.upload(
                ctx.scratch(QSCALE),
                HostBytes::from_vec(bytemuck::cast_slice(&q).to_vec()),
            );
            if !ctx.streaming() {
                // For after_setup (the guard's densities).
                ctx.copy(ctx.scratch(QSCALE), ctx.host_scratch(HOST_QSCALE), 8);
            }
        }
        ctx.launch(
            &kernels::OCCUPANCY,
            vec![],
            vec![
                Arg::Read(src),
                Arg::I32x4(i4(dims, 0)),
                Arg::Write(ctx.scratch(OCC)),
                Arg::I32x4(i4(nb, OCC_SHIFT as i32)),
                Arg::F32(base_hu),
            ],
            nb,
            None,
        );
        occupancy_distances(ctx, nb);
        let nblocks: usize = nb.iter().product();
        if !ctx.streaming() {
            ctx.copy(ctx.scratch(OCC), ctx.host_scratch(0), nblocks * 4);
            ctx.launch(
                &kernels::BLOCK_MIN,
                vec![],
                vec![
                    Arg::Read(src),
                    Arg::I32x4(i4(dims, 0)),
                    Arg::Write(ctx.scratch(BLOCK_MIN)),
                    Arg::I32x4(i4(nb, OCC_SHIFT as i32)),
                ],
                nb,
                None,
            );
            ctx.copy(ctx.scratch(BLOCK_MIN), ctx.host_scratch(1), nblocks * 4);
        }
        let batch = ctx.subject().batch;
        let ScratchLayout { stored, image, .. } =
            self.scratch(ctx.device(), b, ctx.streaming(), batch)?;
        let n = b.stored_voxels();
        let mut voxels = src;
        if let Some(k) = stored {
            // 16-bit copy: int16 needs the brick's largest |value|, which the occupancy holds.
            let (q, dst) = (ctx.scratch(QSCALE), ctx.scratch(k));
            ctx.launch(
                &kernels::ABS_MAX,
                vec![],
                vec![
                    Arg::Read(ctx.scratch(OCC)),
                    Arg::U32(nblocks as u32),
                    Arg::Write(q),
                ],
                [1, 1, 1],
                None,
            );
            ctx.launch(
                &kernels::QUANTIZE,
                vec![("STORAGE", self.storage.define().to_string())],
                vec![
                    Arg::Read(src),
                    Arg::Write(dst),
                    Arg::U32(n as u32),
                    Arg::Read(q),
                    Arg::F32(base_hu),
                ],
                [n.max(1), 1, 1],
                Some([256, 1, 1]),
            );
            voxels = dst;
        }
        if let Some(k) = image {
            ctx.copy(voxels, ctx.scratch(k), n * self.storage.bytes());
        }
        Ok(())
    }

    fn after_setup(&self, ctx: &mut AfterSetupCtx<'_, Drr>) -> Result<(), NodeError> {
        let bytes = ctx.read_host_scratch(0)?;
        let occ: &[f32] =
            bytemuck::try_cast_slice(&bytes).map_err(|e| NodeError::new(e.to_string()))?;
        let nb = blocks(ctx.part_info()?.brick.stored_dims());
        let materials = match &self.materials {
            Some(m) => {
                let q = ctx.read_host_scratch(HOST_QSCALE)?;
                let q: &[f32] =
                    bytemuck::try_cast_slice(&q).map_err(|e| NodeError::new(e.to_string()))?;
                Some(m.kernel_args(q.get(1).copied().unwrap_or(0.0)))
            }
            None => None,
        };
        let mut occupancy = Occupancy::of_grid(occ, nb);
        // Where base_hu has a density, empty blocks add it: rays must cross them all.
        occupancy.empty_adds = materials.is_some_and(|a| a.density(a.base_hu) != 0.0);
        ctx.set_meta(ctx.scratch(OCC), 0, occupancy);
        let mins = ctx.read_host_scratch(1)?;
        let mins: &[f32] =
            bytemuck::try_cast_slice(&mins).map_err(|e| NodeError::new(e.to_string()))?;
        let solid = match &materials {
            Some(a) => march_materials::solid(a, mins, occ, nb, self.storage),
            None => Solid::find(mins, occ, nb, self.storage),
        };
        if let Some(solid) = solid {
            ctx.set_meta(ctx.scratch(BLOCK_MIN), 0, solid);
        }
        Ok(())
    }

    fn after_frame(
        &self,
        ctx: &drr_engine::record::AfterFrameCtx<'_, Drr>,
    ) -> Result<(), NodeError> {
        if ctx.streaming() {
            return Ok(());
        }
        let Some(w) = ctx.meta(ctx.host_scratch(1)).and_then(Meta::witnesses) else {
            return Ok(());
        };
        let check = |bytes: &[u8], f: &dyn Fn(&[f32]) -> Result<(), String>| {
            bytemuck::try_cast_slice::<u8, f32>(bytes)
                .map_err(|e| e.to_string())
                .and_then(f)
        };
        let checked = if w.picked {
            ctx.read_host(ctx.host_scratch(2), |b| check(b, &|v| w.check_picked(v)))
        } else {
            ctx.host_copy(ctx.output(0), |b| check(b, &|tile| w.check(tile)))
        };
        checked.unwrap_or(Ok(())).map_err(NodeError::new)
    }

    fn record_frame(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let scene = ctx.subject();
        let views = frame_views(ctx)?;
        let part = ctx.part_info()?;
        let b = &part.brick;
        let tile = ctx.output(0);
        let p = &views[0].projection;
        if p.rows * p.cols > scene.detector[0] * scene.detector[1] || p.cols > scene.detector[1] {
            return Err(NodeError::new(format!(
                "view detector {}x{} is larger than the session's {}x{}",
                p.rows, p.cols, scene.detector[0], scene.detector[1]
            )));
        }
        // Nothing to draw: an empty brick, or one the views miss. Rays go only where the
        // brick's occupied blocks are.
        let region = match ctx.meta(ctx.scratch(OCC)).and_then(Meta::occupancy) {
            Some(o) if o.empty_adds => Some(b.region(self.model)),
            Some(o) if o.empty() => None,
            Some(o) => o.occupied_region(b, self.model),
            None => Some(b.region(self.model)),
        };
        let args: Vec<Option<kernels::MarchArgs>> = views
            .iter()
            .map(|v| {
                region.and_then(|region| march_args(&part.grid, b, region, self.step_voxels, v))
            })
            .collect();
        // One rectangle for the batch: the union of the views' (a view's pixels outside its
        // own rectangle have rays that miss the brick, and march to 0).
        let Some(rect) = args.iter().flatten().map(|a| a.rect).reduce(|u, r| {
            let (r0, c0) = (u[0].min(r[0]), u[1].min(r[1]));
            let (r1, c1) = (
                (u[0] + u[2]).max(r[0] + r[2]),
                (u[1] + u[3]).max(r[1] + r[3]),
            );
            [r0, c0, r1 - r0, c1 - c0]
        }) else {
            ctx.set_meta(tile, 0, TileRect::EMPTY);
            return Ok(());
        };
        let a = args
            .iter()
            .flatten()
            .next()
            .expect("a view with a rectangle");
        let mut rays = Vec::with_capacity(views.len() * MarchView::FLOATS);
        for a in &args {
            rays.extend(a.map_or(MarchView::MISS, |a| a.view()).floats());
        }
        let rays_at = ctx.scratch(VIEWS);
        ctx.upload(
            rays_at,
            HostBytes::from_vec(bytemuck::cast_slice(&rays).to_vec()),
        );
        let rect = TileRect {
            row0: rect[0] as usize,
            col0: rect[1] as usize,
            rows: rect[2] as usize,
            cols: rect[3] as usize,
        };
        let layout = self.scratch(ctx.device(), b, ctx.streaming(), scene.batch)?;
        let image = layout.image.is_some();
        let volume = match (layout.image, layout.stored) {
            (Some(k), _) | (None, Some(k)) => ctx.scratch(k),
            (None, None) => ctx.input(0),
        };
        let acc_double = self.double_accumulator(ctx.device())?;
        // Double sums on the buffer path march eight pixels in SIMD lanes (CPUs).
        let lanes = acc_double && !image;
        // Work items per ray: GPUs (the image path) split each sampled ray `segments` ways.
        let segments = if image && self.model != Model::Exact {
            self.segments as usize
        } else {
            1
        };
        // The views of a block of columns follow each other (march.cl's view_and_col).
        let n = views.len();
        let (kernel, global, local) = if lanes {
            (
                &kernels::MARCH_LANES,
                [n * rect.cols.div_ceil(8).next_multiple_of(4), rect.rows, 1],
                Some([4, 8, 1]),
            )
        } else {
            let s = segments;
            (
                &kernels::MARCH,
                [n * rect.cols.next_multiple_of(16), rect.rows, s],
                Some([16, 16 / s, s]),
            )
        };
        let idx64 = a
            .dims
            .iter()
            .take(3)
            .map(|&d| d.max(0) as u64)
            .product::<u64>()
            >= 1 << 31;
        let r = [
            rect.row0 as i32,
            rect.col0 as i32,
            rect.rows as i32,
            rect.cols as i32,
        ];
        let channels = self.channels();
        let mut defines = vec![
            ("MODEL", self.model_define().to_string()),
            ("SAMPLER", if image { "1" } else { "0" }.to_string()),
            ("STORAGE", self.storage.define().to_string()),
            ("ACC_DOUBLE", if acc_double { "1" } else { "0" }.to_string()),
            ("IDX64", if idx64 { "1" } else { "0" }.to_string()),
            (
                "GROUP",
                if image { self.samples_per_lookup } else { 1 }.to_string(),
            ),
            ("SEGMENTS", segments.to_string()),
        ];
        let mut args = vec![
            Arg::Read(volume),
            Arg::Write(tile),
            Arg::I32x4(a.origin),
            Arg::I32x4(a.dims),
            Arg::F32x4(a.lo),
            Arg::F32x4(a.hi),
            Arg::Read(rays_at),
            Arg::I32(n as i32),
            Arg::I32x4(r),
            Arg::F32(a.step_mm),
            Arg::F32x4(a.centre),
            Arg::I32x4(a.core_lo),
            Arg::I32x4(a.core_hi),
            Arg::Read(ctx.scratch(OCC)),
            Arg::I32x4(a.blocks),
            Arg::Read(ctx.scratch(QSCALE)),
        ];
        if let Some(m) = &self.materials {
            defines.push(("MATERIALS", channels.to_string()));
            // base_hu itself is in qscale (set at setup); the classification needs only the
            // curve and the bounds.
            args.extend(march_materials::launch_args(&m.kernel_args(0.0)));
        }
        ctx.launch(kernel, defines, args, global, local);
        ctx.set_meta(tile, rect.pixels() * n * 4 * channels, rect);
        // Pixels that cannot be zero, checked once the frame is done (see guard.rs).
        let solid = if ctx.streaming() {
            None
        } else {
            ctx.meta(ctx.scratch(BLOCK_MIN)).and_then(Meta::solid)
        };
        if let Some(solid) = solid {
            let w = batch_witnesses(part, self.model, self.step_voxels, views, rect, solid);
            let step = if self.model == Model::Exact {
                0.0
            } else {
                self.step_voxels
            };
            let bound = tile_bound(part, solid.max_value, step);
            // A tile the host will not see whole (added up on its device) sends back its
            // witnesses; one changed in place by a later node is not checked.
            let picked = !ctx.has_host_copy(tile) && !ctx.written_by_others(tile);
            if picked && !w.is_empty() {
                let at = |i: usize| {
                    w.get(i).map_or(-1, |w| {
                        (w.view * rect.pixels()
                            + (w.row - rect.row0) * rect.cols
                            + (w.col - rect.col0)) as i32
                    })
                };
                let (values, host) = (ctx.scratch(WITNESS_VALUES), ctx.host_scratch(2));
                ctx.launch(
                    &kernels::PICK,
                    vec![],
                    vec![
                        Arg::Read(tile),
                        Arg::I32x4([at(0), at(1), at(2), at(3)]),
                        Arg::Write(values),
                        Arg::U32((rect.pixels() * n) as u32),
                        Arg::I32(channels as i32),
                    ],
                    [WITNESSES_PER_TILE, 1, 1],
                    None,
                );
                ctx.copy(values, host, WITNESSES_PER_TILE * 4);
            }
            ctx.set_meta(
                ctx.host_scratch(1),
                0,
                TileWitnesses {
                    brick: b.index,
                    rect,
                    views: n,
                    picked: picked && !w.is_empty(),
                    witnesses: w,
                    bound,
                    channels,
                },
            );
        }
        Ok(())
    }
}

/// Empty blocks learn how far the empty space around them reaches (one jump skips it): three
/// passes over the occupancy grid of `nb` blocks, one an axis, through scratch 2 and 3.
fn occupancy_distances(ctx: &mut RecordCtx<'_, Drr>, nb: [usize; 3]) {
    let (occ, dx, dxy) = (ctx.scratch(OCC), ctx.scratch(2), ctx.scratch(3));
    let dims = [nb[0] as i32, nb[1] as i32, nb[2] as i32, 0];
    for (axis, src, dst) in [(0, occ, dx), (1, dx, dxy), (2, dxy, occ)] {
        ctx.launch(
            &kernels::OCC_DISTANCE,
            vec![],
            vec![
                Arg::Read(src),
                Arg::Write(dst),
                Arg::I32x4(dims),
                Arg::I32(axis),
                Arg::I32(axis),
            ],
            nb,
            None,
        );
    }
}

/// Witnesses for a batch's tile: up to [`WITNESSES_PER_TILE`], one a view from views spread
/// over the batch (its first, last and those between), so that a launch that skipped some views
/// is caught as one that did not run.
fn batch_witnesses(
    part: &BrickPart,
    model: Model,
    step_voxels: f32,
    views: &[View],
    rect: TileRect,
    solid: &Solid,
) -> Vec<super::guard::Witness> {
    let n = views.len();
    if n == 1 {
        return witnesses(part, model, step_voxels, &views[0], rect, solid, 0);
    }
    let mut picks: Vec<usize> = (0..WITNESSES_PER_TILE)
        .map(|i| i * (n - 1) / (WITNESSES_PER_TILE - 1))
        .collect();
    picks.dedup();
    let mut out = Vec::with_capacity(WITNESSES_PER_TILE);
    for k in picks {
        let w = witnesses(part, model, step_voxels, &views[k], rect, solid, k);
        out.extend(w.into_iter().next());
    }
    out
}
