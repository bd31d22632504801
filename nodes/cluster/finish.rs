//! Rank 0's global filters on the summed image: a session of its own with a source node
//! holding the sum.

use std::sync::Arc;

use drr_engine::{
    Backend, Describe, DescribeCtx, DeviceInfo, Executor, Frame, HostBytes, MemDesc, Node,
    NodeError, ParamProblem, PlacementRequest, Port, RecordCtx, Session, Stage, Vocabulary,
};
use serde::{Deserialize, Serialize};

use super::codec::{f32_bytes, f32s};
use super::layout::placeable;
use crate::graph_builder::GraphBuilder;
use crate::render::{DrrError, Image};
use crate::vocab::{GlobalFilter, IMAGE_OUT, ImageKind, ImageMeta, Meta, On};

/// The image rank 0 filters: a source node with the summed image.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Summed {}

/// Nodes of rank 0's filter graph: the summed image, then the graph's global filters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) enum FinishNode {
    Summed(Summed),
    GlobalFilter(GlobalFilter),
}

/// The types of rank 0's filter graph: its subject is the image size, its view the summed
/// image of one frame; it has no parts, and its metadata is the DRR vocabulary's (the global
/// filters read and write an [`ImageMeta`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct FinishVocabulary;

impl Vocabulary for FinishVocabulary {
    type Subject = FinishSubject;
    type View = FinishView;
    type Part = ();
    type Meta = Meta;
}

pub(super) struct FinishSubject {
    pub(super) detector: [usize; 2],
}

/// Bytes of the summed image, shared with the upload.
pub(super) struct ImageBytes(Vec<u8>);
impl AsRef<[u8]> for ImageBytes {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}

pub(super) struct FinishView {
    pub(super) rows: usize,
    pub(super) cols: usize,
    pub(super) data: Arc<ImageBytes>,
}

impl Node for Summed {
    type V = FinishVocabulary;

    fn kind(&self) -> &'static str {
        "Summed"
    }
    fn inputs(&self) -> &'static [Port] {
        &[]
    }
    fn outputs(&self) -> &'static [Port] {
        IMAGE_OUT
    }
    fn describe(
        &self,
        ctx: &DescribeCtx<'_, FinishVocabulary>,
    ) -> Result<Describe<FinishVocabulary>, NodeError> {
        let s = ctx.subject;
        Ok(Describe {
            outputs: vec![(
                MemDesc::buffer_f32(s.detector[0] * s.detector[1]),
                Stage::Frame,
            )],
            ..Describe::default()
        })
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, FinishVocabulary>) -> Result<(), NodeError> {
        let v = ctx.view()?;
        let out = ctx.output(0);
        let (rows, cols) = (v.rows, v.cols);
        ctx.upload(out, HostBytes::new(v.data.clone()));
        ctx.set_meta(
            out,
            rows * cols * 4,
            ImageMeta {
                rows,
                cols,
                kind: ImageKind::LineIntegral,
                window: None,
            },
        );
        Ok(())
    }
}

// GlobalFilter belongs to the DRR vocabulary; its kernels, which read neither subject nor
// view, are recorded here through its vocabulary-free methods.
impl Node for FinishNode {
    type V = FinishVocabulary;

    fn kind(&self) -> &'static str {
        match self {
            FinishNode::Summed(n) => n.kind(),
            FinishNode::GlobalFilter(n) => n.kind(),
        }
    }
    fn inputs(&self) -> &'static [Port] {
        match self {
            FinishNode::Summed(n) => n.inputs(),
            FinishNode::GlobalFilter(n) => n.inputs(),
        }
    }
    fn outputs(&self) -> &'static [Port] {
        match self {
            FinishNode::Summed(n) => n.outputs(),
            FinishNode::GlobalFilter(n) => n.outputs(),
        }
    }
    fn check(&self) -> Vec<ParamProblem> {
        match self {
            FinishNode::Summed(n) => n.check(),
            FinishNode::GlobalFilter(n) => n.check(),
        }
    }
    fn is_noop(&self) -> bool {
        match self {
            FinishNode::Summed(n) => n.is_noop(),
            FinishNode::GlobalFilter(n) => n.is_noop(),
        }
    }
    fn placement(&self) -> PlacementRequest {
        match self {
            FinishNode::Summed(n) => n.placement(),
            FinishNode::GlobalFilter(n) => n.placement(),
        }
    }
    fn describe(
        &self,
        ctx: &DescribeCtx<'_, FinishVocabulary>,
    ) -> Result<Describe<FinishVocabulary>, NodeError> {
        match self {
            FinishNode::Summed(n) => n.describe(ctx),
            FinishNode::GlobalFilter(n) => n.describe_in(ctx),
        }
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_, FinishVocabulary>) -> Result<(), NodeError> {
        match self {
            FinishNode::Summed(n) => n.record_setup(ctx),
            FinishNode::GlobalFilter(n) => n.record_setup_in(ctx),
        }
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, FinishVocabulary>) -> Result<(), NodeError> {
        match self {
            FinishNode::Summed(n) => n.record_frame(ctx),
            FinishNode::GlobalFilter(n) => n.record_frame_in(ctx, 1),
        }
    }
}

/// Rank 0's global filters, as a session of their own on rank 0's devices (the same kernels,
/// on the same placement, as in one process).
pub(super) struct Finish<B: Backend> {
    pub(super) session: Session<B, FinishNode>,
}

impl<B: Backend> Finish<B> {
    pub(super) fn new(
        exec: &Executor<B>,
        filters: &[(String, GlobalFilter)],
        devices: &[DeviceInfo],
        detector: [usize; 2],
        notes: &mut Vec<String>,
    ) -> Result<Option<Finish<B>>, DrrError> {
        if filters.is_empty() {
            return Ok(None);
        }
        let mut g = GraphBuilder::new();
        let mut prev = g.node("summed!", FinishNode::Summed(Summed {}));
        for (name, f) in filters {
            let mut on = f.on.clone();
            if !placeable(&on, devices) {
                notes.push(format!(
                    "{name}: no {on:?} device on rank 0; filtering on the host"
                ));
                on = On::Host;
            }
            let filter = GlobalFilter {
                ops: f.ops.clone(),
                on,
            };
            prev = g.after(prev, name.clone(), FinishNode::GlobalFilter(filter));
        }
        let graph = Arc::new(g.build("rank 0 global filters")?);
        let subject = Arc::new(FinishSubject { detector });
        let plan = drr_engine::Plan::build(&graph, devices, &vec![1.0; devices.len()], &*subject)?;
        let session = Session::new(exec, graph, plan, subject)?;
        Ok(Some(Finish { session }))
    }

    pub(super) fn run(
        &mut self,
        rows: usize,
        cols: usize,
        data: Vec<f32>,
    ) -> Result<(Image, Frame<FinishVocabulary>), DrrError> {
        let view = FinishView {
            rows,
            cols,
            data: Arc::new(ImageBytes(f32_bytes(&data))),
        };
        let frame = self.session.render(&view)?;
        let meta = frame
            .output_meta
            .as_deref()
            .and_then(Meta::image)
            .copied()
            .ok_or(DrrError::NoImage)?;
        let n = meta.rows * meta.cols;
        let data = f32s(&frame.output.bytes()[..n * 4]);
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(DrrError::NonFinitePixel {
                row: i / cols,
                col: i % cols,
                value: data[i],
            });
        }
        Ok((
            Image {
                rows: meta.rows,
                cols: meta.cols,
                kind: meta.kind,
                window: meta.window,
                data,
            },
            frame,
        ))
    }
}
