//! `Composite`: adds the tiles into the image. Line integrals are additive, so the sum of the
//! bricks' tiles is the whole volume's image. Tiles are added in part order, starting as soon as
//! the first arrives, so the result is the same bit for bit whatever finishes first.

use drr_engine::{
    Arg, Describe, DescribeCtx, MemDesc, Node, NodeError, PlacementRequest, Port, RecordCtx,
    ResourceId, Stage,
};
use serde::{Deserialize, Serialize};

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
        Ok(Describe {
            outputs: vec![(
                MemDesc::buffer_f32(rows * cols * ctx.subject.batch),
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
        // A batch's images one after the other; each tile holds one rectangle per view.
        let n = rows * cols;
        let all = n * views.len();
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
                [cols, rows, views.len()],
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
                    [r[3] as usize, r[2] as usize, views.len()],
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
