//! Filters: `PreFilter` per brick (once per volume), `PostFilter` per tile and `GlobalFilter` on
//! the composite (every frame). Each runs its operations in order, in place on its input when
//! nothing else reads it (otherwise on a copy).

use drr_engine::{
    Arg, Describe, DescribeCtx, Node, NodeError, ParamProblem, PlacementRequest, Port, RecordCtx,
    ResourceId, Stage,
};
use serde::{Deserialize, Serialize};

use super::{
    BRICK_IN, BRICK_OUT, IMAGE_IN, IMAGE_OUT, ImageKind, ImageMeta, On, TILE_IN, TILE_OUT,
    TileRect, finite, linear_global, problem,
};
use crate::kernels;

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

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PostOp {
    GainOffset { gain: f32, offset: f32 },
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
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GlobalFilter {
    pub ops: Vec<GlobalOp>,
    #[serde(default)]
    pub on: On,
}

const WG: Option<[usize; 3]> = Some([256, 1, 1]);

/// Copies `src` to `dst` unless the node works in place; returns the buffer to work on.
fn working(ctx: &mut RecordCtx<'_>, bytes: usize) -> ResourceId {
    let (src, dst) = (ctx.input(0), ctx.output(0));
    if !ctx.in_place(0) && bytes > 0 {
        ctx.copy(src, dst, bytes);
    }
    dst
}

fn gain_offset(ctx: &mut RecordCtx<'_>, buf: ResourceId, n: usize, gain: f32, offset: f32) {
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

impl Node for PreFilter {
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
                        out.push(problem("mu_water_per_mm", format!("{mu_water_per_mm} must be positive (water is about 0.019 /mm at 70 keV)")));
                    }
                }
                PreOp::GainOffset { gain, offset } => {
                    finite("gain", *gain, &mut out);
                    finite("offset", *offset, &mut out);
                }
            }
        }
        out
    }
    fn is_noop(&self) -> bool {
        self.ops.is_empty()
    }
    fn describe(&self, ctx: &DescribeCtx<'_>) -> Result<Describe, NodeError> {
        Ok(Describe {
            outputs: vec![(ctx.input(0)?, Stage::Setup)],
            in_place: Some(0),
            ..Describe::default()
        })
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        let b = &ctx.part_info::<crate::brick::BrickPart>()?.brick;
        let n = b.stored_voxels();
        let dst = working(ctx, n * 4);
        for op in &self.ops {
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
                    WG,
                ),
                PreOp::GainOffset { gain, offset } => gain_offset(ctx, dst, n, *gain, *offset),
            }
        }
        Ok(())
    }
}

impl Node for PostFilter {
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
            let PostOp::GainOffset { gain, offset } = op;
            finite("gain", *gain, &mut out);
            finite("offset", *offset, &mut out);
        }
        out
    }
    fn is_noop(&self) -> bool {
        self.ops.is_empty()
    }
    fn describe(&self, ctx: &DescribeCtx<'_>) -> Result<Describe, NodeError> {
        Ok(Describe {
            outputs: vec![(ctx.input(0)?, Stage::Frame)],
            in_place: Some(0),
            ..Describe::default()
        })
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        let src = ctx.input(0);
        let rect = *ctx
            .meta::<TileRect>(src)
            .ok_or_else(|| NodeError::new("tile without a rectangle"))?;
        let bytes = ctx.valid_bytes(src);
        let dst = working(ctx, bytes);
        ctx.set_meta(dst, bytes, rect);
        let n = bytes / 4;
        if n == 0 {
            return Ok(());
        }
        for op in &self.ops {
            let PostOp::GainOffset { gain, offset } = op;
            gain_offset(ctx, dst, n, *gain, *offset);
        }
        Ok(())
    }
}

impl Node for GlobalFilter {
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
                _ => {}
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
    fn describe(&self, ctx: &DescribeCtx<'_>) -> Result<Describe, NodeError> {
        Ok(Describe {
            outputs: vec![(ctx.input(0)?, Stage::Frame)],
            scratch: vec![("limits", drr_engine::MemDesc::buffer_f32(2))],
            in_place: Some(0),
            ..Describe::default()
        })
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        let (src, limits) = (ctx.input(0), ctx.scratch(0));
        let mut meta = *ctx
            .meta::<ImageMeta>(src)
            .ok_or_else(|| NodeError::new("image without a shape"))?;
        let n = meta.rows * meta.cols;
        let dst = working(ctx, n * 4);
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
                    ctx.launch(
                        &kernels::MIN_MAX,
                        vec![("WG", "256".to_string())],
                        vec![Arg::Read(dst), Arg::U32(n as u32), Arg::Write(limits)],
                        [256, 1, 1],
                        WG,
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
            ctx.launch(kernel, defines, full, linear_global(n), WG);
        }
        ctx.set_meta(dst, n * 4, meta);
        Ok(())
    }
}
