//! Filters: `PreFilter` per brick (once per volume), `PostFilter` per tile and `GlobalFilter` on
//! the composite (every frame). Each runs its operations in order, in place on its input when
//! nothing else reads it (otherwise on a copy).

use drr_engine::{
    Arg, Describe, DescribeCtx, HostBytes, MemDesc, Node, NodeError, ParamProblem,
    PlacementRequest, Port, RecordCtx, ResourceId, RevisedPart, Stage, Vocabulary,
};
use serde::{Deserialize, Serialize};

use super::physics::{DensityCurve, ScatterFrom, check_density, check_noise, material_args};
use super::{
    BRICK_IN, BRICK_OUT, Drr, IMAGE_IN, IMAGE_OUT, ImageKind, Meta, On, TILE_IN, TILE_OUT,
    TileRect, finite, frame_views, linear_global, problem,
};
use crate::brick::BrickPart;
use crate::kernels::{self, physics as phys, smooth};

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
    /// Voxels below `below` become 0 (for example keeping only bone).
    Threshold {
        below: f32,
    },
    Clamp {
        low: f32,
        high: f32,
    },
    /// Separable 3D Gaussian, truncated at ceil(3 sigma), zero outside the volume. Sigma is in
    /// voxels of the grid the op sees (coarse voxels after a Downsample).
    Gaussian {
        sigma_voxels: f32,
    },
    /// Box average of factor^3 voxels into one (outside the volume counts as 0): renders on a
    /// grid `factor` times coarser, a speed mode. Later ops see the coarse brick.
    Downsample {
        factor: u32,
    },
    /// HU -> the density (g/cm³) of material `index` where the voxel is that material, else 0:
    /// material k holds HU <= `upper_hu[k]` (ascending), the last one everything above. One
    /// per-material branch of a polychromatic graph (see `physics::graph`).
    Material {
        index: u32,
        upper_hu: Vec<f32>,
        #[serde(default)]
        density: DensityCurve,
    },
    /// A CT coded by a label volume (`physics::labels::code_labels`, on the host) -> the
    /// density (g/cm³) of material `index` where the voxel is that material, else 0. Reads
    /// only coded voxels: `drr render --label-volume` (see `physics::graph`) makes them.
    LabelMaterial {
        index: u32,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreFilter {
    pub ops: Vec<PreOp>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PostOp {
    GainOffset {
        gain: f32,
        offset: f32,
    },
    /// 2D Gaussian blur, truncated at ceil(3 sigma). Blurring is linear, so blurring each tile
    /// (grown by the radius, zero outside it) and adding the tiles blurs the sum.
    Gaussian2D {
        sigma_px: f32,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PostFilter {
    pub ops: Vec<PostOp>,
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
    /// [level - window/2, level + window/2] -> [0, 1], clamped.
    WindowLevel {
        window: f32,
        level: f32,
    },
    /// x^gamma, x clamped to [0, 1] first.
    Gamma {
        gamma: f32,
    },
    /// The image's [min, max] -> [0, 1] (a flat image becomes 0).
    Normalise,
    /// 2D Gaussian smoothing of the whole image, truncated at ceil(3 sigma), zero outside it.
    Gaussian2D {
        sigma_px: f32,
    },
    /// Adds a scatter estimate to an intensity image (I/I0): S = spr (q ⊗ g) / (1 ⊗ g), g a
    /// Gaussian of `sigma_px` truncated at ceil(3 sigma), q the primary or p ln(1/p)
    /// (`physics::scatter` states the model and its limits).
    Scatter {
        spr: f32,
        sigma_px: f32,
        #[serde(default)]
        source: ScatterFrom,
    },
    /// Poisson photon counts at `photons_per_pixel` in the open field plus Gaussian electronic
    /// noise (σ in photons) on an intensity image, from Philox keyed by `seed` per pixel.
    Noise {
        photons_per_pixel: f64,
        #[serde(default)]
        electronic_sigma: f64,
        #[serde(default)]
        seed: u64,
    },
    /// -ln(max(x, floor)): an intensity back to a line integral.
    LineIntegral {
        floor: f32,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GlobalFilter {
    pub ops: Vec<GlobalOp>,
    #[serde(default)]
    pub on: On,
}

/// Largest Gaussian sigma accepted, in voxels or pixels: beyond it the filter costs more than
/// the render and the truncated kernel spans hundreds of samples.
const MAX_SIGMA: f32 = 50.0;
/// Largest downsampling factor accepted.
const MAX_FACTOR: u32 = 16;

fn check_sigma(field: &'static str, sigma: f32, out: &mut Vec<ParamProblem>) {
    if !(sigma.is_finite() && sigma > 0.0 && sigma <= MAX_SIGMA) {
        out.push(problem(
            field,
            format!("{sigma} must be greater than 0 and at most {MAX_SIGMA}"),
        ));
    }
}

fn check_range(low: f32, high: f32, out: &mut Vec<ParamProblem>) {
    finite("low", low, out);
    finite("high", high, out);
    if low.is_finite() && high.is_finite() && high < low {
        out.push(problem(
            "high",
            format!("{high} must not be below low {low}"),
        ));
    }
}

const WG: Option<[usize; 3]> = Some([256, 1, 1]);

/// Copies `src` to `dst` unless the node works in place; returns the buffer to work on.
fn working<V: Vocabulary>(ctx: &mut RecordCtx<'_, V>, bytes: usize) -> ResourceId {
    let (src, dst) = (ctx.input(0), ctx.output(0));
    if !ctx.in_place(0) && bytes > 0 {
        ctx.copy(src, dst, bytes);
    }
    dst
}

fn gain_offset<V: Vocabulary>(
    ctx: &mut RecordCtx<'_, V>,
    buf: ResourceId,
    n: usize,
    gain: f32,
    offset: f32,
) {
    ctx.launch(
        &kernels::GAIN_OFFSET,
        vec![],
        vec![
            Arg::ReadWrite(buf),
            Arg::U32(n as u32),
            Arg::F32(gain),
            Arg::F32(offset),
        ],
        linear_global(n),
        WG,
    );
}

/// One Gaussian's taps inside a node's weight buffer.
#[derive(Clone, Copy, Debug)]
struct Taps {
    offset: usize,
    radius: usize,
}

/// The taps of the Gaussians with these sigmas, concatenated into one weight buffer.
fn tap_table(sigmas: impl IntoIterator<Item = f32>) -> (Vec<f32>, Vec<Taps>) {
    let (mut all, mut at) = (Vec::new(), Vec::new());
    for s in sigmas {
        let w = smooth::gaussian_taps(s);
        at.push(Taps {
            offset: all.len(),
            radius: w.len() / 2,
        });
        all.extend(w);
    }
    (all, at)
}

fn upload_taps<V: Vocabulary>(ctx: &mut RecordCtx<'_, V>, r: ResourceId, taps: &[f32]) {
    ctx.upload(r, HostBytes::from_vec(bytemuck::cast_slice(taps).to_vec()));
}

/// The detector rectangle, as kernels take it.
fn rect4(r: TileRect) -> [i32; 4] {
    [r.row0 as i32, r.col0 as i32, r.rows as i32, r.cols as i32]
}

/// `r` grown by `radius` pixels along columns (`axis` 0) or rows (1), within rows x cols.
fn grow(r: TileRect, radius: usize, axis: usize, [rows, cols]: [usize; 2]) -> TileRect {
    let g = |start: usize, len: usize, limit: usize| {
        let s = start.saturating_sub(radius);
        (s, (start + len + radius).min(limit) - s)
    };
    let mut out = r;
    if axis == 0 {
        (out.col0, out.cols) = g(r.col0, r.cols, cols);
    } else {
        (out.row0, out.rows) = g(r.row0, r.rows, rows);
    }
    out
}

/// A separable 2D Gaussian: `buf` (covering `rect`) through `tmp` and back into `buf`, grown
/// by the radius (clamped to `detector`); returns the grown rectangle.
fn gaussian2d<V: Vocabulary>(
    ctx: &mut RecordCtx<'_, V>,
    (buf, tmp, weights): (ResourceId, ResourceId, ResourceId),
    rect: TileRect,
    taps: Taps,
    detector: [usize; 2],
) -> Result<TileRect, NodeError> {
    let wide = grow(rect, taps.radius, 0, detector);
    let tall = grow(wide, taps.radius, 1, detector);
    let room = ctx.desc(buf).bytes().min(ctx.desc(tmp).bytes()) / 4;
    if tall.pixels() > room {
        return Err(NodeError::new(format!(
            "a blurred tile of {}x{} pixels does not fit its {room}-pixel buffer",
            tall.rows, tall.cols
        )));
    }
    for (axis, (src, dst), (from, to)) in
        [(0, (buf, tmp), (rect, wide)), (1, (tmp, buf), (wide, tall))]
    {
        ctx.launch(
            &kernels::GAUSS2D_PASS,
            vec![],
            vec![
                Arg::Read(src),
                Arg::Write(dst),
                Arg::I32x4(rect4(from)),
                Arg::I32x4(rect4(to)),
                Arg::Read(weights),
                Arg::I32x4([taps.offset as i32, taps.radius as i32, axis, 0]),
            ],
            [to.cols, to.rows, 1],
            Some([16, 16, 1]),
        );
    }
    Ok(tall)
}

/// Where a pre-filter step reads or writes: the input brick (read only unless the node works
/// in place), the output brick, or a work buffer of the input's size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Buf {
    Input,
    Output,
    Work(usize),
}

/// One command of a pre-filter chain, on abstract buffers.
#[derive(Debug)]
enum Step<'a> {
    Copy {
        src: Buf,
        dst: Buf,
        bytes: usize,
    },
    Map {
        op: &'a PreOp,
        buf: Buf,
        voxels: usize,
    },
    Pass {
        src: Buf,
        dst: Buf,
        dims: [usize; 3],
        axis: usize,
        taps: Taps,
    },
    Down {
        src: Buf,
        dst: Buf,
        fine_dims: [usize; 3],
        coarse_dims: [usize; 3],
        /// Fine index (in the fine brick) of the first fine voxel of coarse voxel 0.
        base: [usize; 3],
        factor: usize,
    },
}

/// A pre-filter chain laid out on buffers, and the part it leaves.
struct Chain<'a> {
    steps: Vec<Step<'a>>,
    /// Bytes of each work buffer.
    works: Vec<usize>,
    taps: Vec<f32>,
    part: BrickPart,
}

/// Work buffer names (unique, so streamed slots never alias two of them).
const WORK: [&str; 4] = ["work0", "work1", "work2", "work3"];

impl PreFilter {
    fn factors(&self) -> impl Iterator<Item = usize> + '_ {
        self.ops.iter().filter_map(|op| match op {
            PreOp::Downsample { factor } if *factor > 1 => Some(*factor as usize),
            _ => None,
        })
    }

    fn downsamples(&self) -> bool {
        self.factors().next().is_some()
    }

    /// Voxels beyond the core (in the brick's own units) the chain needs so that every voxel
    /// the march reads (core +- 1) comes out as on the unsplit volume: walking back from the
    /// end, a Gaussian adds its radius and a Downsample multiplies by its factor.
    fn needed_halo(&self) -> usize {
        self.ops.iter().rev().fold(1usize, |h, op| match op {
            PreOp::Gaussian { sigma_voxels } => h + smooth::gaussian_radius(*sigma_voxels),
            PreOp::Downsample { factor } => h.saturating_mul((*factor).max(1) as usize),
            _ => h,
        })
    }

    /// The chain's steps for `part`, reading the input in place or not.
    fn chain(&self, part: &BrickPart, in_place: bool) -> Result<Chain<'_>, NodeError> {
        if !part.brick.stores_halo(self.needed_halo()) {
            return Err(NodeError::new(format!(
                "needs {} voxels of halo around brick {} but it stores {:?}..{:?} around core \
                 {:?}..{:?}; put chained Gaussian and Downsample ops in one PreFilter",
                self.needed_halo(),
                part.brick.index,
                part.brick.stored_start,
                part.brick.stored_end,
                part.brick.core_start,
                part.brick.core_end
            )));
        }
        let mut taps = Vec::new();
        // The final part, to size the output.
        let mut last = part.clone();
        for f in self.factors() {
            if !last.brick.aligned_to(f) {
                return Err(NodeError::new(format!(
                    "brick {} core {:?}..{:?} is not cut on multiples of {f}; a Downsample \
                     after another PreFilter's Downsample must be in the same PreFilter",
                    last.brick.index, last.brick.core_start, last.brick.core_end
                )));
            }
            last = last.coarsened(f);
        }
        let out_bytes = last.brick.stored_voxels() * 4;
        // Bytes each work buffer must hold.
        let mut works: Vec<usize> = Vec::new();
        // A writable buffer other than `not` holding `bytes`: the output if it is big enough,
        // else a work buffer (grown, or added when all are taken).
        let mut other = |not: Buf, bytes: usize| {
            if not != Buf::Output && bytes <= out_bytes {
                return Buf::Output;
            }
            let k = (0..works.len())
                .find(|&k| not != Buf::Work(k))
                .unwrap_or_else(|| {
                    works.push(0);
                    works.len() - 1
                });
            works[k] = works[k].max(bytes);
            Buf::Work(k)
        };
        let mut steps = Vec::new();
        let mut cur = if in_place { Buf::Output } else { Buf::Input };
        let mut p = part.clone();
        for op in &self.ops {
            let voxels = p.brick.stored_voxels();
            match op {
                PreOp::HuToMu { .. }
                | PreOp::GainOffset { .. }
                | PreOp::Threshold { .. }
                | PreOp::Clamp { .. }
                | PreOp::Material { .. }
                | PreOp::LabelMaterial { .. } => {
                    if cur == Buf::Input {
                        let dst = other(cur, voxels * 4);
                        steps.push(Step::Copy {
                            src: cur,
                            dst,
                            bytes: voxels * 4,
                        });
                        cur = dst;
                    }
                    steps.push(Step::Map {
                        op,
                        buf: cur,
                        voxels,
                    });
                }
                PreOp::Gaussian { sigma_voxels } => {
                    let w = smooth::gaussian_taps(*sigma_voxels);
                    let t = Taps {
                        offset: taps.len(),
                        radius: w.len() / 2,
                    };
                    taps.extend(w);
                    for axis in 0..3 {
                        let dst = other(cur, voxels * 4);
                        steps.push(Step::Pass {
                            src: cur,
                            dst,
                            dims: p.brick.stored_dims(),
                            axis,
                            taps: t,
                        });
                        cur = dst;
                    }
                }
                PreOp::Downsample { factor } if *factor > 1 => {
                    let f = *factor as usize;
                    let q = p.coarsened(f);
                    let dst = other(cur, q.brick.stored_voxels() * 4);
                    let (fine, coarse) = (&p.brick, &q.brick);
                    steps.push(Step::Down {
                        src: cur,
                        dst,
                        fine_dims: fine.stored_dims(),
                        coarse_dims: coarse.stored_dims(),
                        base: [0, 1, 2].map(|a| f * coarse.stored_start[a] - fine.stored_start[a]),
                        factor: f,
                    });
                    cur = dst;
                    p = q;
                }
                PreOp::Downsample { .. } => {}
            }
        }
        if cur != Buf::Output {
            steps.push(Step::Copy {
                src: cur,
                dst: Buf::Output,
                bytes: out_bytes,
            });
        }
        if works.len() > WORK.len() {
            return Err(NodeError::new(format!(
                "needs {} work buffers",
                works.len()
            )));
        }
        Ok(Chain {
            steps,
            works,
            taps,
            part: p,
        })
    }
}

impl Node for PreFilter {
    type V = Drr;

    fn kind(&self) -> &'static str {
        "PreFilter"
    }
    fn inputs(&self) -> &'static [Port] {
        BRICK_IN
    }
    fn outputs(&self) -> &'static [Port] {
        BRICK_OUT
    }
    fn check(&self) -> Vec<ParamProblem> {
        let mut out = Vec::new();
        for op in &self.ops {
            match op {
                PreOp::HuToMu { mu_water_per_mm } => {
                    if !(mu_water_per_mm.is_finite() && *mu_water_per_mm > 0.0) {
                        out.push(problem(
                            "mu_water_per_mm",
                            format!("{mu_water_per_mm} must be positive (water is about 0.019 /mm at 70 keV)"),
                        ));
                    }
                }
                PreOp::GainOffset { gain, offset } => {
                    finite("gain", *gain, &mut out);
                    finite("offset", *offset, &mut out);
                }
                PreOp::Threshold { below } => finite("below", *below, &mut out),
                PreOp::Clamp { low, high } => check_range(*low, *high, &mut out),
                PreOp::Gaussian { sigma_voxels } => {
                    check_sigma("sigma_voxels", *sigma_voxels, &mut out)
                }
                PreOp::Downsample { factor } => {
                    if *factor == 0 || *factor > MAX_FACTOR {
                        out.push(problem(
                            "factor",
                            format!("{factor} must be between 1 and {MAX_FACTOR}"),
                        ));
                    }
                }
                PreOp::Material {
                    index, upper_hu, ..
                } => check_density(*index, upper_hu, &mut out),
                PreOp::LabelMaterial { index } => {
                    if *index as usize >= crate::physics::materials::MAX_MATERIALS {
                        out.push(problem(
                            "index",
                            format!(
                                "{index}: materials 0 to {}",
                                crate::physics::materials::MAX_MATERIALS - 1
                            ),
                        ));
                    }
                }
            }
        }
        out
    }
    fn is_noop(&self) -> bool {
        self.ops.is_empty()
    }
    fn halo(&self) -> usize {
        self.needed_halo()
    }
    fn alignment(&self) -> usize {
        self.factors().fold(1usize, usize::saturating_mul)
    }
    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        let part = ctx.part_info()?;
        let mut scratch = Vec::new();
        let chain = self.chain(part, false)?;
        let mut works = chain.works.clone();
        if !self.downsamples() {
            // Whether the engine grants in place is decided after this: size for either.
            let other = self.chain(part, true)?.works;
            works.resize(works.len().max(other.len()), 0);
            for (w, o) in works.iter_mut().zip(other) {
                *w = (*w).max(o);
            }
        }
        if !chain.taps.is_empty() {
            scratch.push(("taps", MemDesc::buffer_f32(chain.taps.len())));
        }
        scratch.extend(
            WORK.iter()
                .zip(works)
                .map(|(&name, bytes)| (name, MemDesc::Buffer { bytes })),
        );
        let coarse = self.downsamples();
        Ok(Describe {
            outputs: vec![(
                if coarse {
                    MemDesc::buffer_f32(chain.part.brick.stored_voxels())
                } else {
                    ctx.input(0)?
                },
                Stage::Setup,
            )],
            scratch,
            // A coarse brick is smaller: written beside the fine one, which is then freed.
            in_place: (!coarse).then_some(0),
            setup_only_inputs: vec![0],
            revised_part: coarse.then(|| RevisedPart(chain.part.clone())),
            ..Describe::default()
        })
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let part = ctx.part_info()?;
        let chain = self.chain(part, ctx.in_place(0))?;
        // Scratch: the taps (when there is a Gaussian), then the work buffers.
        let taps = (!chain.taps.is_empty()).then(|| ctx.scratch(0));
        if let Some(t) = taps {
            upload_taps(ctx, t, &chain.taps);
        }
        let first_work = usize::from(taps.is_some());
        let res = |b: Buf| match b {
            Buf::Input => ctx.input(0),
            Buf::Output => ctx.output(0),
            Buf::Work(k) => ctx.scratch(first_work + k),
        };
        let i4 = |v: [usize; 3], w: usize| [v[0] as i32, v[1] as i32, v[2] as i32, w as i32];
        let mut launches = Vec::new();
        for step in &chain.steps {
            match step {
                Step::Copy { src, dst, bytes } => {
                    launches.push(Cmd::Copy(res(*src), res(*dst), *bytes))
                }
                Step::Map { op, buf, voxels } => {
                    let (kernel, mut args) = match op {
                        PreOp::HuToMu { mu_water_per_mm } => {
                            (&kernels::HU_TO_MU, vec![Arg::F32(*mu_water_per_mm)])
                        }
                        PreOp::GainOffset { gain, offset } => (
                            &kernels::GAIN_OFFSET,
                            vec![Arg::F32(*gain), Arg::F32(*offset)],
                        ),
                        PreOp::Threshold { below } => (&kernels::THRESHOLD, vec![Arg::F32(*below)]),
                        PreOp::Clamp { low, high } => {
                            (&kernels::CLAMP_RANGE, vec![Arg::F32(*low), Arg::F32(*high)])
                        }
                        PreOp::Material {
                            index,
                            upper_hu,
                            density,
                        } => (
                            &phys::MATERIAL_DENSITY,
                            material_args(*index, upper_hu, *density),
                        ),
                        PreOp::LabelMaterial { index } => {
                            (&phys::CODED_DENSITY, vec![Arg::I32(*index as i32)])
                        }
                        PreOp::Gaussian { .. } | PreOp::Downsample { .. } => {
                            return Err(NodeError::new("not an element-wise op"));
                        }
                    };
                    let mut full = vec![Arg::ReadWrite(res(*buf)), Arg::U32(*voxels as u32)];
                    full.append(&mut args);
                    launches.push(Cmd::Launch(kernel, full, linear_global(*voxels), WG));
                }
                Step::Pass {
                    src,
                    dst,
                    dims,
                    axis,
                    taps: t,
                } => {
                    let taps = taps.ok_or_else(|| NodeError::new("taps missing"))?;
                    launches.push(Cmd::Launch(
                        &kernels::GAUSS3D_PASS,
                        vec![
                            Arg::Read(res(*src)),
                            Arg::Write(res(*dst)),
                            Arg::I32x4(i4(*dims, *axis)),
                            Arg::Read(taps),
                            Arg::I32(t.offset as i32),
                            Arg::I32(t.radius as i32),
                        ],
                        *dims,
                        None,
                    ));
                }
                Step::Down {
                    src,
                    dst,
                    fine_dims,
                    coarse_dims,
                    base,
                    factor,
                } => launches.push(Cmd::Launch(
                    &kernels::DOWNSAMPLE3D,
                    vec![
                        Arg::Read(res(*src)),
                        Arg::Write(res(*dst)),
                        Arg::I32x4(i4(*fine_dims, *factor)),
                        Arg::I32x4(i4(*base, 0)),
                        Arg::I32x4(i4(*coarse_dims, 0)),
                    ],
                    *coarse_dims,
                    None,
                )),
            }
        }
        for c in launches {
            match c {
                Cmd::Copy(src, dst, bytes) => ctx.copy(src, dst, bytes),
                Cmd::Launch(kernel, args, global, local) => {
                    ctx.launch(kernel, vec![], args, global, local)
                }
            }
        }
        Ok(())
    }
}

/// A command resolved to resources, before it is recorded.
enum Cmd {
    Copy(ResourceId, ResourceId, usize),
    Launch(
        &'static drr_engine::KernelDef,
        Vec<Arg>,
        [usize; 3],
        Option<[usize; 3]>,
    ),
}

impl PostFilter {
    /// Blurs spread a tile across its rectangle, one view's at a time.
    pub(crate) fn batches(&self) -> bool {
        self.sigmas().next().is_none()
    }

    fn sigmas(&self) -> impl Iterator<Item = f32> + '_ {
        self.ops.iter().filter_map(|op| match op {
            PostOp::Gaussian2D { sigma_px } => Some(*sigma_px),
            PostOp::GainOffset { .. } => None,
        })
    }
}

impl Node for PostFilter {
    type V = Drr;

    fn kind(&self) -> &'static str {
        "PostFilter"
    }
    fn inputs(&self) -> &'static [Port] {
        TILE_IN
    }
    fn outputs(&self) -> &'static [Port] {
        TILE_OUT
    }
    fn check(&self) -> Vec<ParamProblem> {
        let mut out = Vec::new();
        for op in &self.ops {
            match op {
                PostOp::GainOffset { gain, offset } => {
                    finite("gain", *gain, &mut out);
                    finite("offset", *offset, &mut out);
                }
                PostOp::Gaussian2D { sigma_px } => check_sigma("sigma_px", *sigma_px, &mut out),
            }
        }
        out
    }
    fn is_noop(&self) -> bool {
        self.ops.is_empty()
    }
    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        let tile = ctx.input(0)?;
        let (taps, _) = tap_table(self.sigmas());
        Ok(Describe {
            // Tiles are sized for the whole detector, so a grown tile fits in place.
            outputs: vec![(tile, Stage::Frame)],
            scratch: if taps.is_empty() {
                vec![]
            } else {
                vec![("taps", MemDesc::buffer_f32(taps.len())), ("blur", tile)]
            },
            in_place: Some(0),
            ..Describe::default()
        })
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let (taps, _) = tap_table(self.sigmas());
        if !taps.is_empty() {
            upload_taps(ctx, ctx.scratch(0), &taps);
        }
        Ok(())
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let src = ctx.input(0);
        let mut rect = *ctx
            .meta(src)
            .and_then(Meta::tile_rect)
            .ok_or_else(|| NodeError::new("tile without a rectangle"))?;
        let bytes = ctx.valid_bytes(src);
        let dst = working(ctx, bytes);
        if bytes / 4 == 0 || rect.is_empty() {
            ctx.set_meta(dst, bytes, rect);
            return Ok(());
        }
        let views = frame_views(ctx)?;
        if views.len() > 1 && !self.batches() {
            return Err(NodeError::new(
                "Gaussian2D takes one view a frame, not a batch",
            ));
        }
        let p = &views[0].projection;
        let detector = [p.rows, p.cols];
        // A batch's tiles lie one after the other, each of the rectangle.
        let pixels = rect.pixels() * views.len();
        let (_, at) = tap_table(self.sigmas());
        let mut gaussians = at.into_iter();
        for op in &self.ops {
            match op {
                PostOp::GainOffset { gain, offset } => {
                    gain_offset(ctx, dst, pixels, *gain, *offset)
                }
                PostOp::Gaussian2D { .. } => {
                    let t = gaussians
                        .next()
                        .ok_or_else(|| NodeError::new("taps missing"))?;
                    let bufs = (dst, ctx.scratch(1), ctx.scratch(0));
                    rect = gaussian2d(ctx, bufs, rect, t, detector)?;
                }
            }
        }
        ctx.set_meta(dst, rect.pixels() * views.len() * 4, rect);
        Ok(())
    }
}

impl GlobalFilter {
    /// Blurs, scatter, noise and windows set by an image's own range look at one image whole
    /// (noise is keyed by the pixel's index in its image).
    pub(crate) fn batches(&self) -> bool {
        !self.ops.iter().any(|op| {
            matches!(
                op,
                GlobalOp::Gaussian2D { .. }
                    | GlobalOp::Window16Auto
                    | GlobalOp::Normalise
                    | GlobalOp::Scatter { .. }
                    | GlobalOp::Noise { .. }
            )
        })
    }

    /// The Gaussians' sigmas, in op order (Gaussian2D and Scatter), for one tap table.
    fn sigmas(&self) -> impl Iterator<Item = f32> + '_ {
        self.ops.iter().filter_map(|op| match op {
            GlobalOp::Gaussian2D { sigma_px } | GlobalOp::Scatter { sigma_px, .. } => {
                Some(*sigma_px)
            }
            _ => None,
        })
    }

    fn scatters(&self) -> bool {
        self.ops
            .iter()
            .any(|op| matches!(op, GlobalOp::Scatter { .. }))
    }
}

/// Largest scatter kernel sigma, pixels: beyond it the separable passes cost more than a frame.
const MAX_SCATTER_SIGMA: f32 = 200.0;

impl Node for GlobalFilter {
    type V = Drr;

    fn kind(&self) -> &'static str {
        "GlobalFilter"
    }
    fn inputs(&self) -> &'static [Port] {
        IMAGE_IN
    }
    fn outputs(&self) -> &'static [Port] {
        IMAGE_OUT
    }
    fn check(&self) -> Vec<ParamProblem> {
        let mut out = Vec::new();
        for op in &self.ops {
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
                GlobalOp::WindowLevel { window, level } => {
                    if !(window.is_finite() && *window > 0.0) {
                        out.push(problem(
                            "window",
                            format!("{window} must be greater than 0"),
                        ));
                    }
                    finite("level", *level, &mut out);
                }
                GlobalOp::Gamma { gamma } => {
                    if !(gamma.is_finite() && *gamma > 0.0) {
                        out.push(problem("gamma", format!("{gamma} must be greater than 0")));
                    }
                }
                GlobalOp::Gaussian2D { sigma_px } => check_sigma("sigma_px", *sigma_px, &mut out),
                GlobalOp::Scatter { spr, sigma_px, .. } => {
                    if !(spr.is_finite() && *spr >= 0.0) {
                        out.push(problem("spr", format!("{spr} must be 0 or more")));
                    }
                    if !(sigma_px.is_finite() && *sigma_px > 0.0 && *sigma_px <= MAX_SCATTER_SIGMA)
                    {
                        out.push(problem(
                            "sigma_px",
                            format!(
                                "{sigma_px} must be greater than 0 and at most {MAX_SCATTER_SIGMA}"
                            ),
                        ));
                    }
                }
                GlobalOp::Noise {
                    photons_per_pixel,
                    electronic_sigma,
                    seed,
                } => check_noise(*photons_per_pixel, *electronic_sigma, *seed, &mut out),
                GlobalOp::LineIntegral { floor } => {
                    if !(floor.is_finite() && *floor > 0.0) {
                        out.push(problem("floor", format!("{floor} must be greater than 0")));
                    }
                }
                GlobalOp::BeerLambert
                | GlobalOp::Invert
                | GlobalOp::Window16Auto
                | GlobalOp::Normalise => {}
            }
        }
        out
    }
    fn is_noop(&self) -> bool {
        self.ops.is_empty()
    }
    fn placement(&self) -> PlacementRequest {
        self.on.request()
    }
    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        self.describe_in(ctx)
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        self.record_setup_in(ctx)
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let views = frame_views(ctx)?.len();
        self.record_frame_in(ctx, views)
    }
}

// The global filters read neither subject nor view, so other vocabularies use them too (rank
// 0's filters of the summed image, nodes/cluster/finish.rs).
impl GlobalFilter {
    pub(crate) fn describe_in<V: Vocabulary<Meta = Meta>>(
        &self,
        ctx: &DescribeCtx<'_, V>,
    ) -> Result<Describe<V>, NodeError> {
        let image = ctx.input(0)?;
        let mut scratch = vec![("limits", MemDesc::buffer_f32(2))];
        let (taps, _) = tap_table(self.sigmas());
        if !taps.is_empty() {
            scratch.push(("taps", MemDesc::buffer_f32(taps.len())));
            scratch.push(("blur", image));
        }
        if self.scatters() {
            scratch.push(("scatter", image));
            scratch.push(("scatter_norm", image));
        }
        Ok(Describe {
            outputs: vec![(image, Stage::Frame)],
            scratch,
            in_place: Some(0),
            ..Describe::default()
        })
    }
    pub(crate) fn record_setup_in<V: Vocabulary<Meta = Meta>>(
        &self,
        ctx: &mut RecordCtx<'_, V>,
    ) -> Result<(), NodeError> {
        let (taps, _) = tap_table(self.sigmas());
        if !taps.is_empty() {
            upload_taps(ctx, ctx.scratch(1), &taps);
        }
        Ok(())
    }
    /// Records the filter over `views` images one after the other (a batch's; 1 otherwise).
    pub(crate) fn record_frame_in<V: Vocabulary<Meta = Meta>>(
        &self,
        ctx: &mut RecordCtx<'_, V>,
        views: usize,
    ) -> Result<(), NodeError> {
        let (src, limits) = (ctx.input(0), ctx.scratch(0));
        let mut meta = *ctx
            .meta(src)
            .and_then(Meta::image)
            .ok_or_else(|| NodeError::new("image without a shape"))?;
        // A batch's images lie one after the other.
        if views > 1 && !self.batches() {
            return Err(NodeError::new(
                "Gaussian2D, Window16Auto and Normalise take one view a frame, not a batch",
            ));
        }
        let n = meta.rows * meta.cols * views;
        let dst = working(ctx, n * 4);
        let (_, at) = tap_table(self.sigmas());
        let mut gaussians = at.into_iter();
        let min_max = |ctx: &mut RecordCtx<'_, V>| {
            ctx.launch(
                &kernels::MIN_MAX,
                vec![("WG", "256".to_string())],
                vec![Arg::Read(dst), Arg::U32(n as u32), Arg::Write(limits)],
                [256, 1, 1],
                WG,
            )
        };
        let auto = || vec![("AUTO_WINDOW", "1".to_string())];
        for op in &self.ops {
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
                    min_max(ctx);
                    meta.kind = ImageKind::Display16;
                    meta.window = None;
                    (
                        &kernels::WINDOW16,
                        vec![Arg::F32(0.0), Arg::F32(1.0), Arg::Read(limits)],
                        auto(),
                    )
                }
                GlobalOp::WindowLevel { window, level } => {
                    meta.kind = ImageKind::Other;
                    let low = level - 0.5 * window;
                    (
                        &kernels::UNIT_WINDOW,
                        vec![Arg::F32(low), Arg::F32(*window), Arg::Read(limits)],
                        vec![],
                    )
                }
                GlobalOp::Normalise => {
                    min_max(ctx);
                    meta.kind = ImageKind::Other;
                    (
                        &kernels::UNIT_WINDOW,
                        vec![Arg::F32(0.0), Arg::F32(1.0), Arg::Read(limits)],
                        auto(),
                    )
                }
                GlobalOp::Gamma { gamma } => {
                    meta.kind = ImageKind::Other;
                    (&kernels::GAMMA_CURVE, vec![Arg::F32(*gamma)], vec![])
                }
                GlobalOp::Gaussian2D { .. } => {
                    let t = gaussians
                        .next()
                        .ok_or_else(|| NodeError::new("taps missing"))?;
                    let whole = TileRect {
                        row0: 0,
                        col0: 0,
                        rows: meta.rows,
                        cols: meta.cols,
                    };
                    let bufs = (dst, ctx.scratch(2), ctx.scratch(1));
                    gaussian2d(ctx, bufs, whole, t, [meta.rows, meta.cols])?;
                    meta.kind = ImageKind::Other;
                    continue;
                }
                GlobalOp::Scatter { spr, source, .. } => {
                    let t = gaussians
                        .next()
                        .ok_or_else(|| NodeError::new("taps missing"))?;
                    let whole = TileRect {
                        row0: 0,
                        col0: 0,
                        rows: meta.rows,
                        cols: meta.cols,
                    };
                    let (q, norm) = (ctx.scratch(3), ctx.scratch(4));
                    ctx.launch(
                        &phys::SCATTER_SOURCE,
                        vec![],
                        vec![
                            Arg::Read(dst),
                            Arg::Write(q),
                            Arg::Write(norm),
                            Arg::U32(n as u32),
                            Arg::I32(i32::from(*source == ScatterFrom::SingleScatter)),
                        ],
                        linear_global(n),
                        WG,
                    );
                    for buf in [q, norm] {
                        let bufs = (buf, ctx.scratch(2), ctx.scratch(1));
                        gaussian2d(ctx, bufs, whole, t, [meta.rows, meta.cols])?;
                    }
                    (
                        &phys::SCATTER_ADD,
                        vec![Arg::Read(q), Arg::Read(norm), Arg::F32(*spr)],
                        vec![],
                    )
                }
                GlobalOp::Noise {
                    photons_per_pixel,
                    electronic_sigma,
                    seed,
                } => {
                    let [s0, s1] = phys::words(*seed);
                    let [n0, n1] = phys::words(photons_per_pixel.to_bits());
                    let [e0, e1] = phys::words(electronic_sigma.to_bits());
                    (
                        &phys::NOISE,
                        vec![Arg::I32x4([s0, s1, 0, 0]), Arg::I32x4([n0, n1, e0, e1])],
                        vec![],
                    )
                }
                GlobalOp::LineIntegral { floor } => {
                    meta.kind = ImageKind::LineIntegral;
                    (&phys::LINE_INTEGRAL_OF, vec![Arg::F32(*floor)], vec![])
                }
            };
            let mut full = vec![Arg::ReadWrite(dst), Arg::U32(n as u32)];
            full.append(&mut args);
            ctx.launch(kernel, defines, full, linear_global(n), WG);
        }
        ctx.set_meta(dst, n * 4, meta);
        Ok(())
    }
}
