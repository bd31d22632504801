//! `Composite`: adds the tiles into the image. Line integrals are additive, so the sum of the
//! bricks' tiles is the whole volume's image. Tiles are added in part order, starting as soon as
//! the first arrives, so the result is the same bit for bit whatever finishes first.

use drr_engine::{
    Arg, Describe, DescribeCtx, MemDesc, Node, NodeError, PlacementRequest, Port, RecordCtx,
    ResourceId, Stage,
};
use serde::{Deserialize, Serialize};

use super::march_materials::planes_of;
use super::{Drr, IMAGE_OUT, ImageKind, ImageMeta, Meta, On, TILES_IN, frame_views, linear_global};
use crate::kernels;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Composite {
    #[serde(default = "with_tiles")]
    pub on: On,
}

fn with_tiles() -> On {
    On::Auto
}

impl Default for Composite {
    fn default() -> Self {
        Composite { on: with_tiles() }
    }
}

impl Node for Composite {
    type V = Drr;

    fn kind(&self) -> &'static str {
        "Composite"
    }
    fn inputs(&self) -> &'static [Port] {
        TILES_IN
    }
    fn outputs(&self) -> &'static [Port] {
        IMAGE_OUT
    }
    fn placement(&self) -> PlacementRequest {
        self.on.request()
    }
    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        let [rows, cols] = ctx.subject.detector;
        let plane = rows * cols * ctx.subject.batch.max(1);
        // A material march's tiles hold one plane per material: so does the image.
        let mut channels = None;
        for tile in ctx.inputs.first().into_iter().flatten() {
            let m = planes_of(tile.bytes(), plane, "a tile").map_err(NodeError::new)?;
            if channels.is_some_and(|c| c != m) {
                return Err(NodeError::new(format!(
                    "tiles of {m} and {} planes: every march must have the same materials",
                    channels.unwrap_or(1)
                )));
            }
            channels = Some(m);
        }
        Ok(Describe {
            outputs: vec![(
                MemDesc::buffer_f32(plane * channels.unwrap_or(1)),
                Stage::Frame,
            )],
            ..Describe::default()
        })
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let views = frame_views(ctx)?;
        let p = &views[0].projection;
        let (rows, cols) = (p.rows, p.cols);
        let image = ctx.output(0);
        // A batch's images one after the other; each tile holds one rectangle per view. A
        // material march's planes follow each other the same way (plane c * views + v).
        let n = rows * cols;
        // The image is sized for the session's detector and batch (this frame's may be less).
        let [max_rows, max_cols] = ctx.subject().detector;
        let channels = planes_of(
            ctx.desc(image).bytes(),
            max_rows * max_cols * ctx.subject().batch.max(1),
            "the image",
        )
        .map_err(NodeError::new)?;
        let planes = views.len() * channels;
        let all = n * planes;
        let tiles: Vec<(ResourceId, [i32; 4])> = ctx
            .inputs(0)
            .iter()
            .filter_map(|&tile| {
                let rect = *ctx.meta(tile).and_then(Meta::tile_rect)?;
                (!rect.is_empty() && ctx.valid_bytes(tile) > 0).then_some((
                    tile,
                    [
                        rect.row0 as i32,
                        rect.col0 as i32,
                        rect.rows as i32,
                        rect.cols as i32,
                    ],
                ))
            })
            .collect();
        let sum = |image: Arg, tile: ResourceId, r: [i32; 4]| {
            vec![
                image,
                Arg::Read(tile),
                Arg::I32x4(r),
                Arg::U32(cols as u32),
                Arg::U32(n as u32),
            ]
        };
        if let [(tile, r)] = tiles[..] {
            // One tile (one brick, one device): one launch writes the whole image. A frame's
            // every command costs a GPU driver a few microseconds, more than this one's work.
            ctx.launch(
                &kernels::PLACE,
                vec![],
                sum(Arg::Write(image), tile, r),
                [cols, rows, planes],
                Some([16, 16, 1]),
            );
        } else {
            ctx.launch(
                &kernels::ZERO,
                vec![],
                vec![Arg::Write(image), Arg::U32(all as u32)],
                linear_global(all),
                Some([256, 1, 1]),
            );
            for (tile, r) in tiles {
                ctx.launch(
                    &kernels::ACCUMULATE,
                    vec![],
                    sum(Arg::ReadWrite(image), tile, r),
                    [r[3] as usize, r[2] as usize, planes],
                    Some([16, 16, 1]),
                );
            }
        }
        ctx.set_meta(
            image,
            all * 4,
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
