//! Compositing in bands: each rank's non-zero boxes of its partial image, added by the band's
//! owner in rank order; what ranks say about a frame; where a frame's time went.

use serde::{Deserialize, Serialize};

use super::codec::Failure;

/// How partial images are summed across ranks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Compositing {
    /// Direct send for more than two ranks and detectors of 512 x 512 pixels or more, else
    /// gather.
    #[default]
    Auto,
    /// Every rank sends its partial image (the bounding box of its non-zero pixels) to rank 0,
    /// which adds them.
    Gather,
    /// The rows are cut into one band per rank; every rank sends each band's non-zero box to
    /// its owner, the owners add in parallel and send their band to rank 0.
    DirectSend,
}

impl Compositing {
    /// The scheme used for `ranks` ranks and `pixels` pixels.
    pub fn resolve(self, ranks: usize, pixels: usize) -> Compositing {
        match self {
            Compositing::Auto if ranks > 2 && pixels >= 512 * 512 => Compositing::DirectSend,
            Compositing::Auto => Compositing::Gather,
            s => s,
        }
    }
}

/// A rectangle of pixels: rows [row0, row0 + rows), cols [col0, col0 + cols).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub(super) struct Rect {
    pub(super) row0: usize,
    pub(super) col0: usize,
    pub(super) rows: usize,
    pub(super) cols: usize,
}

/// Rows [r0, r1) of band `b` of `n` over `rows` rows.
pub(super) fn band(b: usize, n: usize, rows: usize) -> (usize, usize) {
    (b * rows / n, (b + 1) * rows / n)
}

/// The bounding box of the non-zero pixels of `image` (`cols` wide) in rows [r0, r1).
pub(super) fn nonzero_box(image: &[f32], cols: usize, (r0, r1): (usize, usize)) -> Rect {
    let (mut lo_r, mut hi_r, mut lo_c, mut hi_c) = (usize::MAX, 0, usize::MAX, 0);
    for r in r0..r1 {
        let row = &image[r * cols..(r + 1) * cols];
        let Some(first) = row.iter().position(|&v| v != 0.0) else {
            continue;
        };
        let last = row.iter().rposition(|&v| v != 0.0).unwrap_or(first);
        lo_r = lo_r.min(r);
        hi_r = r + 1;
        lo_c = lo_c.min(first);
        hi_c = hi_c.max(last + 1);
    }
    if lo_r == usize::MAX {
        Rect::default()
    } else {
        Rect {
            row0: lo_r,
            col0: lo_c,
            rows: hi_r - lo_r,
            cols: hi_c - lo_c,
        }
    }
}

pub(super) fn crop(image: &[f32], cols: usize, r: Rect) -> Vec<f32> {
    let mut out = Vec::with_capacity(r.rows * r.cols);
    for row in r.row0..r.row0 + r.rows {
        out.extend_from_slice(&image[row * cols + r.col0..row * cols + r.col0 + r.cols]);
    }
    out
}

/// Adds `data` (covering `r`, in image coordinates) into `acc`, which covers rows from `row0`.
pub(super) fn add_rect(acc: &mut [f32], cols: usize, row0: usize, r: Rect, data: &[f32]) {
    for k in 0..r.rows {
        let dst = &mut acc[(r.row0 + k - row0) * cols + r.col0..][..r.cols];
        for (d, s) in dst.iter_mut().zip(&data[k * r.cols..(k + 1) * r.cols]) {
            *d += *s;
        }
    }
}

/// What a rank says about its frame, with its pixels.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub(super) struct RankFrame {
    /// Its partial render, host wall time.
    pub(super) render_ns: u64,
    /// When the partial image was ready, in its own clock.
    pub(super) done_ns: u64,
    /// March time of each of its devices (its order in the cluster), ns.
    pub(super) march_ns: Vec<Option<u64>>,
    pub(super) rect: Rect,
}

/// Rank 0's word after each frame, to every rank.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub(super) struct Status {
    pub(super) failed: Option<Failure>,
    /// New weights for every device of the cluster (the Dynamic policy re-splits).
    pub(super) rebalance: Option<Vec<f64>>,
}

/// Where a frame's time went, measured at rank 0 (all ns).
#[derive(Clone, Debug, Default, Serialize)]
pub struct CompositeStats {
    pub scheme: Compositing,
    /// Each rank's partial render (host wall).
    pub render_ns: Vec<u64>,
    /// From the last rank's partial image being ready to rank 0 having the sum (rank clocks
    /// aligned by the offsets measured at setup): the compositing cost on the critical path.
    pub composite_ns: u64,
    /// Rank 0's own steps: the exchange (waiting included), adding, collecting the bands.
    pub exchange_ns: u64,
    pub sum_ns: u64,
    pub collect_ns: u64,
    /// The global filters on the sum.
    pub filter_ns: u64,
    /// Pixel bytes rank 0 received.
    pub bytes_in: usize,
    /// Pixel bytes every rank sent, summed.
    pub bytes_moved: usize,
    /// March time of every device of the cluster (cluster order).
    pub march_ns: Vec<Option<u64>>,
}
