//! Similarity between a rendered DRR (the "moving" image) and a target X-ray: the CPU
//! references, accumulated in f64. Higher is more similar for every metric; the optimizers
//! minimise its negative.
//!
//! Every metric takes per-pixel weights in [0, 1] (a target mask: 0 drops collimator edges or
//! burnt-in text, 1 keeps the pixel; fractions come from a mask averaged down a pyramid). The
//! target side is checked once ([`Prepared::new`]); a rendered image that is constant on the mask
//! (the volume is not in view) scores 0 for the correlations and 0 (or 1 normalised) for mutual
//! information, the value of "no information".
//!
//! | metric | value | invariant to |
//! |---|---|---|
//! | NCC | [-1, 1] | gain > 0 and offset of either image (exactly) |
//! | gradient NCC | [-1, 1] | the same (Sobel is linear; offsets vanish) |
//! | multiscale NCC | [-1, 1] | the same (the patch epsilon scales with each image's variance) |
//! | MI, NMI | [0, ln bins], [1, 2] | gain (either sign) and offset exactly; other monotone maps approximately (the histogram's bins move, see the tests) |

use serde::{Deserialize, Serialize};

/// A similarity measure. In RON: `Ncc`, `GradNcc`, `Mncc(patch_px: 13, ...)`, `Mi(bins: 32, ...)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Metric {
    /// Normalised cross-correlation of the intensities.
    Ncc,
    /// The mean of the NCC of the Sobel x gradients and the NCC of the y gradients (gradient
    /// correlation, Penney et al. 1998): edges only, so soft-tissue contrast and a smooth
    /// background do not matter.
    GradNcc,
    /// DiffPose's multiscale NCC: `global_weight * NCC + (1 - global_weight) * mean NCC over
    /// every patch_px x patch_px window` (windows `stride_px` apart; DiffPose uses stride 1,
    /// patch 13 at its 256 px detector, weights 0.5 / 0.5).
    Mncc {
        patch_px: usize,
        stride_px: usize,
        global_weight: f64,
    },
    /// Mutual information of a joint histogram of `bins` x `bins` with cubic B-spline Parzen
    /// windows (Mattes et al. 2003), bins spanning each image's range on the mask. `normalized`:
    /// Studholme's (H(a) + H(b)) / H(a, b) instead of H(a) + H(b) - H(a, b) (nats).
    Mi { bins: usize, normalized: bool },
}

impl Metric {
    /// DiffPose's setting.
    pub const MNCC: Metric = Metric::Mncc {
        patch_px: 13,
        stride_px: 1,
        global_weight: 0.5,
    };
    pub const MI: Metric = Metric::Mi {
        bins: 32,
        normalized: false,
    };

    /// The name the CLI takes (`--metric ncc|gradncc|mncc|mi`).
    pub fn name(&self) -> &'static str {
        match self {
            Metric::Ncc => "ncc",
            Metric::GradNcc => "gradncc",
            Metric::Mncc { .. } => "mncc",
            Metric::Mi {
                normalized: false, ..
            } => "mi",
            Metric::Mi {
                normalized: true, ..
            } => "nmi",
        }
    }

    /// The same metric for a detector `factor` times coarser: patches shrink with the pixels
    /// (to 3 at least), so they cover the same part of the image.
    pub fn at_detector_factor(&self, factor: usize) -> Metric {
        match *self {
            Metric::Mncc {
                patch_px,
                stride_px,
                global_weight,
            } if factor > 1 => Metric::Mncc {
                patch_px: (patch_px / factor).max(3),
                stride_px: (stride_px / factor).max(1),
                global_weight,
            },
            m => m,
        }
    }
}

/// Why a similarity cannot be measured. `what` names the image ("target", "rendered DRR").
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum MetricError {
    #[error("{what} holds {len} values for {rows}x{cols} pixels")]
    Shape {
        what: &'static str,
        len: usize,
        rows: usize,
        cols: usize,
    },
    #[error("{what} pixel ({row}, {col}) is {value} (not finite)")]
    NotFinite {
        what: &'static str,
        row: usize,
        col: usize,
        value: f32,
    },
    #[error("weight at pixel ({row}, {col}) is {value}: weights must be finite and in [0, 1]")]
    BadWeight { row: usize, col: usize, value: f32 },
    #[error("{what} is constant ({value}) where the mask keeps it: no similarity can be measured")]
    Constant { what: &'static str, value: f64 },
    #[error("the mask keeps {kept} pixels; {metric} needs at least {needed}")]
    TooFewPixels {
        kept: usize,
        needed: usize,
        metric: &'static str,
    },
    #[error("{metric}: `{field}` {message}")]
    Parameter {
        metric: &'static str,
        field: &'static str,
        message: String,
    },
}

/// The fewest pixels a mask must keep: fewer cannot say anything about a pose.
pub const MIN_PIXELS: usize = 16;

/// A metric set up for one target: the target checked, its gradients and eroded weights made.
#[derive(Clone, Debug)]
pub struct Prepared {
    metric: Metric,
    rows: usize,
    cols: usize,
    weights: Vec<f64>,
    target: Vec<f64>,
    /// GradNcc: the target's gradients, the weights eroded by the Sobel window, and which of the
    /// two components vary on them (a component constant on the target correlates with nothing).
    gradients: Option<Gradients>,
}

#[derive(Clone, Debug)]
struct Gradients {
    x: Vec<f64>,
    y: Vec<f64>,
    weights: Vec<f64>,
    use_x: bool,
    use_y: bool,
}

impl Prepared {
    /// Checks the target and mask (`weights` None: every pixel counts) and sets the metric up.
    pub fn new(
        metric: Metric,
        target: &[f32],
        rows: usize,
        cols: usize,
        weights: Option<&[f32]>,
    ) -> Result<Prepared, MetricError> {
        check_shape("target", target.len(), rows, cols)?;
        check_finite("target", target, cols)?;
        let weights: Vec<f64> = match weights {
            None => vec![1.0; target.len()],
            Some(w) => {
                check_shape("mask", w.len(), rows, cols)?;
                if let Some(i) = w
                    .iter()
                    .position(|v| !(v.is_finite() && (0.0..=1.0).contains(v)))
                {
                    return Err(MetricError::BadWeight {
                        row: i / cols,
                        col: i % cols,
                        value: w[i],
                    });
                }
                w.iter().map(|&v| v as f64).collect()
            }
        };
        let name = metric.name();
        let kept = weights.iter().filter(|w| **w > 0.0).count();
        if kept < MIN_PIXELS {
            return Err(MetricError::TooFewPixels {
                kept,
                needed: MIN_PIXELS,
                metric: name,
            });
        }
        let target: Vec<f64> = target.iter().map(|&v| v as f64).collect();
        if let Some(value) = constant_on(&target, &weights) {
            return Err(MetricError::Constant {
                what: "target",
                value,
            });
        }
        let param = |field, message: String| MetricError::Parameter {
            metric: name,
            field,
            message,
        };
        let mut gradients = None;
        match metric {
            Metric::Ncc => {}
            Metric::GradNcc => {
                if rows < 3 || cols < 3 {
                    return Err(param(
                        "detector",
                        format!("{rows}x{cols}: the Sobel window needs 3x3 pixels"),
                    ));
                }
                let (x, y) = sobel(&target, rows, cols);
                let weights = erode3(&weights, rows, cols);
                let kept = weights.iter().filter(|w| **w > 0.0).count();
                if kept < MIN_PIXELS {
                    return Err(MetricError::TooFewPixels {
                        kept,
                        needed: MIN_PIXELS,
                        metric: "gradncc (the mask shrunk by the Sobel window)",
                    });
                }
                let (use_x, use_y) = (
                    constant_on(&x, &weights).is_none(),
                    constant_on(&y, &weights).is_none(),
                );
                if !(use_x || use_y) {
                    return Err(MetricError::Constant {
                        what: "target's gradient",
                        value: 0.0,
                    });
                }
                gradients = Some(Gradients {
                    x,
                    y,
                    weights,
                    use_x,
                    use_y,
                });
            }
            Metric::Mncc {
                patch_px,
                stride_px,
                global_weight,
            } => {
                if patch_px < 2 || patch_px > rows.min(cols) {
                    return Err(param(
                        "patch_px",
                        format!("{patch_px} must be at least 2 and fit the {rows}x{cols} detector"),
                    ));
                }
                if stride_px == 0 {
                    return Err(param("stride_px", "must be at least 1".into()));
                }
                if !(global_weight.is_finite() && (0.0..=1.0).contains(&global_weight)) {
                    return Err(param(
                        "global_weight",
                        format!("{global_weight} must be in [0, 1]"),
                    ));
                }
                let table = PatchTable::new(&target, &target, &weights, rows, cols);
                if table.patches(patch_px, stride_px).next().is_none() {
                    return Err(param(
                        "patch_px",
                        format!("no {patch_px} px patch keeps half its pixels under the mask"),
                    ));
                }
            }
            Metric::Mi { bins, .. } => {
                if !(4..=1024).contains(&bins) {
                    return Err(param("bins", format!("{bins} must be in 4..=1024")));
                }
            }
        }
        Ok(Prepared {
            metric,
            rows,
            cols,
            weights,
            target,
            gradients,
        })
    }

    pub fn metric(&self) -> Metric {
        self.metric
    }

    pub fn shape(&self) -> [usize; 2] {
        [self.rows, self.cols]
    }

    /// The similarity of `moving` (a rendered DRR of the target's shape) to the target.
    pub fn score(&self, moving: &[f32]) -> Result<f64, MetricError> {
        check_shape("rendered DRR", moving.len(), self.rows, self.cols)?;
        check_finite("rendered DRR", moving, self.cols)?;
        let m: Vec<f64> = moving.iter().map(|&v| v as f64).collect();
        let (rows, cols) = (self.rows, self.cols);
        Ok(match self.metric {
            Metric::Ncc => ncc(&m, &self.target, &self.weights).unwrap_or(0.0),
            Metric::GradNcc => {
                let g = self.gradients.as_ref().expect("made for GradNcc");
                let (mx, my) = sobel(&m, rows, cols);
                let mut sum = 0.0;
                if g.use_x {
                    sum += ncc(&mx, &g.x, &g.weights).unwrap_or(0.0);
                }
                if g.use_y {
                    sum += ncc(&my, &g.y, &g.weights).unwrap_or(0.0);
                }
                sum / (g.use_x as u8 + g.use_y as u8) as f64
            }
            Metric::Mncc {
                patch_px,
                stride_px,
                global_weight,
            } => {
                let global = ncc(&m, &self.target, &self.weights).unwrap_or(0.0);
                let patches = patch_ncc_mean(
                    &m,
                    &self.target,
                    &self.weights,
                    [rows, cols],
                    patch_px,
                    stride_px,
                );
                global_weight * global + (1.0 - global_weight) * patches
            }
            Metric::Mi { bins, normalized } => {
                mutual_information(&m, &self.target, &self.weights, bins, normalized)
            }
        })
    }

    /// Whether `moving` varies where the mask keeps the target: false when the volume is out
    /// of view (the DRR is empty there) and no metric can tell one pose from another.
    pub fn overlaps(&self, moving: &[f32]) -> bool {
        let m: Vec<f64> = moving.iter().map(|&v| v as f64).collect();
        m.len() == self.weights.len() && constant_on(&m, &self.weights).is_none()
    }
}

fn check_shape(
    what: &'static str,
    len: usize,
    rows: usize,
    cols: usize,
) -> Result<(), MetricError> {
    if rows == 0 || cols == 0 || len != rows * cols {
        return Err(MetricError::Shape {
            what,
            len,
            rows,
            cols,
        });
    }
    Ok(())
}

fn check_finite(what: &'static str, image: &[f32], cols: usize) -> Result<(), MetricError> {
    match image.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(MetricError::NotFinite {
            what,
            row: i / cols,
            col: i % cols,
            value: image[i],
        }),
        None => Ok(()),
    }
}

/// The value of `a` when it is the same (to 1e-12 of its magnitude) at every pixel of weight
/// > 0, else None.
pub fn constant_on(a: &[f64], w: &[f64]) -> Option<f64> {
    let kept = || a.iter().zip(w).filter(|(_, w)| **w > 0.0).map(|(v, _)| *v);
    let (lo, hi) = kept().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    if !lo.is_finite() {
        return Some(0.0); // nothing kept
    }
    (hi - lo <= 1e-12 * lo.abs().max(hi.abs())).then_some(lo)
}

/// Weighted NCC, two passes (means, then centred sums) for accuracy; None when either image is
/// constant on the weights.
pub fn ncc(a: &[f64], b: &[f64], w: &[f64]) -> Option<f64> {
    let total: f64 = w.iter().sum();
    if total <= 0.0 {
        return None;
    }
    let (mut ma, mut mb) = (0.0, 0.0);
    for ((a, b), w) in a.iter().zip(b).zip(w) {
        ma += w * a;
        mb += w * b;
    }
    ma /= total;
    mb /= total;
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for ((a, b), w) in a.iter().zip(b).zip(w) {
        let (da, db) = (a - ma, b - mb);
        ab += w * da * db;
        aa += w * da * da;
        bb += w * db * db;
    }
    // Variances at rounding level of the means are constants.
    let floor = |m: f64| total * (m * 1e-12).powi(2);
    if aa <= floor(ma) || bb <= floor(mb) {
        return None;
    }
    Some((ab / (aa * bb).sqrt()).clamp(-1.0, 1.0))
}

/// Sobel gradients (x along columns, y along rows), unnormalised; 0 on the border rows and
/// columns (where the window does not fit; [`erode3`] gives those pixels weight 0).
pub fn sobel(a: &[f64], rows: usize, cols: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut gx, mut gy) = (vec![0.0; a.len()], vec![0.0; a.len()]);
    let at = |r: usize, c: usize| a[r * cols + c];
    for r in 1..rows.saturating_sub(1) {
        for c in 1..cols.saturating_sub(1) {
            gx[r * cols + c] = (at(r - 1, c + 1) + 2.0 * at(r, c + 1) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r, c - 1) + at(r + 1, c - 1));
            gy[r * cols + c] = (at(r + 1, c - 1) + 2.0 * at(r + 1, c) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r - 1, c) + at(r - 1, c + 1));
        }
    }
    (gx, gy)
}

/// The weight of a gradient pixel: the least weight under its 3x3 window, so an edge of the mask
/// (a collimator blade, burnt-in text) makes no gradient of its own; 0 on the border.
pub fn erode3(w: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    let mut out = vec![0.0; w.len()];
    for r in 1..rows.saturating_sub(1) {
        for c in 1..cols.saturating_sub(1) {
            let mut m = f64::INFINITY;
            for dr in 0..3 {
                for dc in 0..3 {
                    m = m.min(w[(r + dr - 1) * cols + c + dc - 1]);
                }
            }
            out[r * cols + c] = m;
        }
    }
    out
}

/// Summed-area tables of the six weighted moments of two images, so any rectangle's sums cost
/// four look-ups (every stride-1 patch of DiffPose's mNCC in O(pixels)).
struct PatchTable {
    cols: usize,
    rows: usize,
    /// (rows + 1) x (cols + 1) entries of [w, wa, wb, waa, wbb, wab].
    sums: Vec<[f64; 6]>,
}

impl PatchTable {
    fn new(a: &[f64], b: &[f64], w: &[f64], rows: usize, cols: usize) -> PatchTable {
        let stride = cols + 1;
        let mut sums = vec![[0.0; 6]; (rows + 1) * stride];
        for r in 0..rows {
            let mut line = [0.0; 6];
            for c in 0..cols {
                let i = r * cols + c;
                let (w, a, b) = (w[i], a[i], b[i]);
                let m = [w, w * a, w * b, w * a * a, w * b * b, w * a * b];
                for k in 0..6 {
                    line[k] += m[k];
                }
                let above = sums[r * stride + c + 1];
                let cell = &mut sums[(r + 1) * stride + c + 1];
                for k in 0..6 {
                    cell[k] = above[k] + line[k];
                }
            }
        }
        PatchTable { cols, rows, sums }
    }

    /// The moments of the `size` x `size` patch with top-left pixel (r, c).
    fn patch(&self, r: usize, c: usize, size: usize) -> [f64; 6] {
        let s = self.cols + 1;
        let (a, b) = (self.sums[r * s + c], self.sums[r * s + c + size]);
        let (d, e) = (
            self.sums[(r + size) * s + c],
            self.sums[(r + size) * s + c + size],
        );
        std::array::from_fn(|k| e[k] - b[k] - d[k] + a[k])
    }

    /// Top-left corners of the patches that keep at least half their area under the mask (the
    /// target's mask decides, so the set does not change with the pose).
    fn patches(&self, size: usize, stride: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        let last = move |n: usize| n.saturating_sub(size);
        (0..=last(self.rows))
            .step_by(stride)
            .flat_map(move |r| (0..=last(self.cols)).step_by(stride).map(move |c| (r, c)))
            .filter(move |&(r, c)| self.patch(r, c, size)[0] >= 0.5 * (size * size) as f64)
    }
}

/// Top-left corners (row, col) of the `size` x `size` patches, `stride` apart, that keep at
/// least half their area under the weights `w`: the patches multiscale NCC averages over.
pub fn patch_corners(
    w: &[f64],
    rows: usize,
    cols: usize,
    size: usize,
    stride: usize,
) -> Vec<(usize, usize)> {
    let zeros = vec![0.0; w.len()];
    PatchTable::new(&zeros, &zeros, w, rows, cols)
        .patches(size, stride)
        .collect()
}

/// Weighted variance of `a` over all of `w`.
fn variance(a: &[f64], w: &[f64]) -> f64 {
    let total: f64 = w.iter().sum();
    let mean = a.iter().zip(w).map(|(a, w)| a * w).sum::<f64>() / total;
    a.iter()
        .zip(w)
        .map(|(a, w)| w * (a - mean).powi(2))
        .sum::<f64>()
        / total
}

/// Relative epsilon of a patch's variance: a flat patch (air, a uniform organ) correlates as 0
/// instead of as noise divided by nothing. It is a fraction of each image's own variance over
/// the mask, so the metric keeps its gain invariance (DiffDRR's fixed 1e-5 does not).
pub const PATCH_EPSILON: f64 = 1e-3;

/// The mean over patches of `cov / sqrt((var_a + eps_a) (var_b + eps_b))`, with
/// eps = [`PATCH_EPSILON`] x the image's variance on the mask. 0 when no patch qualifies.
pub fn patch_ncc_mean(
    a: &[f64],
    b: &[f64],
    w: &[f64],
    [rows, cols]: [usize; 2],
    size: usize,
    stride: usize,
) -> f64 {
    let (ea, eb) = (
        PATCH_EPSILON * variance(a, w),
        PATCH_EPSILON * variance(b, w),
    );
    if ea <= 0.0 || eb <= 0.0 {
        return 0.0; // a constant image correlates with nothing
    }
    // Centre both images first: the tables then sum small numbers (no cancellation).
    let total: f64 = w.iter().sum();
    let mean = |x: &[f64]| x.iter().zip(w).map(|(x, w)| x * w).sum::<f64>() / total;
    let (ma, mb) = (mean(a), mean(b));
    let ca: Vec<f64> = a.iter().map(|v| v - ma).collect();
    let cb: Vec<f64> = b.iter().map(|v| v - mb).collect();
    let table = PatchTable::new(&ca, &cb, w, rows, cols);
    let (mut sum, mut n) = (0.0, 0usize);
    for (r, c) in table.patches(size, stride) {
        let [sw, sa, sb, saa, sbb, sab] = table.patch(r, c, size);
        let (pa, pb) = (sa / sw, sb / sw);
        let cov = sab / sw - pa * pb;
        let va = (saa / sw - pa * pa).max(0.0);
        let vb = (sbb / sw - pb * pb).max(0.0);
        sum += cov / ((va + ea) * (vb + eb)).sqrt();
        n += 1;
    }
    if n == 0 { 0.0 } else { sum / n as f64 }
}

/// The cubic B-spline, support (-2, 2), integrating to 1.
pub fn bspline3(u: f64) -> f64 {
    let u = u.abs();
    if u < 1.0 {
        (4.0 - 6.0 * u * u + 3.0 * u * u * u) / 6.0
    } else if u < 2.0 {
        (2.0 - u).powi(3) / 6.0
    } else {
        0.0
    }
}

/// The range of `a` over the pixels of weight > 0.
fn range_on(a: &[f64], w: &[f64]) -> (f64, f64) {
    a.iter()
        .zip(w)
        .filter(|(_, w)| **w > 0.0)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), (v, _)| {
            (l.min(*v), h.max(*v))
        })
}

/// Bin coordinate of each value: [lo, hi] maps to [1, bins - 2], so the spline's support stays
/// inside the histogram (Mattes' padding); a constant image sits at 1.
pub fn bin_coordinates(a: &[f64], w: &[f64], bins: usize) -> Vec<f64> {
    let (lo, hi) = range_on(a, w);
    let span = hi - lo;
    a.iter()
        .map(|&v| {
            if span > 0.0 {
                ((v - lo) / span).clamp(0.0, 1.0) * (bins - 3) as f64 + 1.0
            } else {
                1.0
            }
        })
        .collect()
}

/// The four bins a value at bin coordinate `t` adds to, and its weight in each.
fn parzen(t: f64, bins: usize) -> (usize, [f64; 4]) {
    let k0 = ((t.floor() as isize) - 1).clamp(0, bins as isize - 4) as usize;
    (k0, std::array::from_fn(|i| bspline3((k0 + i) as f64 - t)))
}

/// The joint histogram (`bins` x `bins`, row = `a`'s bin), normalised to sum 1.
pub fn joint_histogram(a: &[f64], b: &[f64], w: &[f64], bins: usize) -> Vec<f64> {
    let (ta, tb) = (bin_coordinates(a, w, bins), bin_coordinates(b, w, bins));
    let mut h = vec![0.0; bins * bins];
    for i in 0..a.len() {
        if w[i] <= 0.0 {
            continue;
        }
        let ((ka, wa), (kb, wb)) = (parzen(ta[i], bins), parzen(tb[i], bins));
        for (p, wa) in wa.iter().enumerate() {
            let row = &mut h[(ka + p) * bins + kb..][..4];
            for (cell, wb) in row.iter_mut().zip(wb) {
                *cell += w[i] * wa * wb;
            }
        }
    }
    let total: f64 = h.iter().sum();
    if total > 0.0 {
        h.iter_mut().for_each(|v| *v /= total);
    }
    h
}

/// Entropies (H(a), H(b), H(a, b)) of a normalised joint histogram, nats.
pub fn entropies(h: &[f64], bins: usize) -> (f64, f64, f64) {
    let ent = |p: f64| if p > 0.0 { -p * p.ln() } else { 0.0 };
    let (mut pa, mut pb) = (vec![0.0; bins], vec![0.0; bins]);
    let mut hab = 0.0;
    for i in 0..bins {
        for j in 0..bins {
            let p = h[i * bins + j];
            pa[i] += p;
            pb[j] += p;
            hab += ent(p);
        }
    }
    (
        pa.into_iter().map(ent).sum(),
        pb.into_iter().map(ent).sum(),
        hab,
    )
}

/// Mutual information (nats) or, `normalized`, (H(a) + H(b)) / H(a, b).
pub fn mutual_information(a: &[f64], b: &[f64], w: &[f64], bins: usize, normalized: bool) -> f64 {
    let (ha, hb, hab) = entropies(&joint_histogram(a, b, w, bins), bins);
    if normalized {
        if hab > 0.0 { (ha + hb) / hab } else { 1.0 }
    } else {
        (ha + hb - hab).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    const R: usize = 40;
    const C: usize = 48;

    /// A smooth image with edges: two blobs and a bar, plus a little texture.
    fn image(seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..R * C)
            .map(|i| {
                let (r, c) = ((i / C) as f64, (i % C) as f64);
                let blob = (-((r - 14.0).powi(2) + (c - 20.0).powi(2)) / 40.0).exp();
                let blob2 = 0.6 * (-((r - 28.0).powi(2) + (c - 34.0).powi(2)) / 25.0).exp();
                let bar = if (c - 10.0).abs() < 3.0 && r > 5.0 {
                    0.8
                } else {
                    0.0
                };
                blob + blob2 + bar + 0.05 * rng.random::<f64>()
            })
            .collect()
    }

    fn f32s(a: &[f64]) -> Vec<f32> {
        a.iter().map(|&v| v as f32).collect()
    }

    /// A mask dropping a collimator border of 3 px and a "burnt-in text" box.
    fn mask() -> Vec<f32> {
        (0..R * C)
            .map(|i| {
                let (r, c) = (i / C, i % C);
                let border = r < 3 || c < 3 || r >= R - 3 || c >= C - 3;
                let text = (5..10).contains(&r) && (30..44).contains(&c);
                if border || text { 0.0 } else { 1.0 }
            })
            .collect()
    }

    /// NCC written out directly over the kept pixels (a boolean mask), no shared code.
    fn direct_ncc(a: &[f64], b: &[f64], keep: &[bool]) -> f64 {
        let idx: Vec<usize> = (0..a.len()).filter(|&i| keep[i]).collect();
        let n = idx.len() as f64;
        let ma = idx.iter().map(|&i| a[i]).sum::<f64>() / n;
        let mb = idx.iter().map(|&i| b[i]).sum::<f64>() / n;
        let cov: f64 = idx.iter().map(|&i| (a[i] - ma) * (b[i] - mb)).sum();
        let va: f64 = idx.iter().map(|&i| (a[i] - ma).powi(2)).sum();
        let vb: f64 = idx.iter().map(|&i| (b[i] - mb).powi(2)).sum();
        cov / (va * vb).sqrt()
    }

    fn keep_of(m: &[f32]) -> Vec<bool> {
        m.iter().map(|w| *w > 0.0).collect()
    }

    fn score(metric: Metric, moving: &[f64], target: &[f64], mask: Option<&[f32]>) -> f64 {
        Prepared::new(metric, &f32s(target), R, C, mask)
            .unwrap()
            .score(&f32s(moving))
            .unwrap()
    }

    #[test]
    fn ncc_matches_direct_computation_with_and_without_mask() {
        let (a, b) = (image(1), image(2));
        let all = vec![true; R * C];
        // Through f32 (the images a renderer gives): compare with the direct f64 formula on
        // the same f32-rounded values.
        let (a32, b32) = (
            f32s(&a).iter().map(|&v| v as f64).collect::<Vec<_>>(),
            f32s(&b).iter().map(|&v| v as f64).collect::<Vec<_>>(),
        );
        let got = score(Metric::Ncc, &a, &b, None);
        assert!((got - direct_ncc(&a32, &b32, &all)).abs() < 1e-12, "{got}");
        let m = mask();
        let got = score(Metric::Ncc, &a, &b, Some(&m));
        let want = direct_ncc(&a32, &b32, &keep_of(&m));
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        // The mask matters: a text box of very different content changes the score.
        let mut c = b.clone();
        for r in 5..10 {
            for col in 30..44 {
                c[r * C + col] = 50.0;
            }
        }
        let masked = score(Metric::Ncc, &a, &c, Some(&m));
        assert!(
            (masked - want).abs() < 1e-6,
            "masked text still counts: {masked}"
        );
        assert!(score(Metric::Ncc, &a, &c, None) < want - 0.1);
    }

    #[test]
    fn ncc_is_invariant_to_gain_and_offset_and_one_for_itself() {
        let (a, b) = (image(3), image(4));
        let base = score(Metric::Ncc, &a, &b, Some(&mask()));
        for (gain, offset) in [(3.5, 100.0), (0.01, -7.0), (1e3, 1e3)] {
            let g: Vec<f64> = a.iter().map(|v| gain * v + offset).collect();
            let s = score(Metric::Ncc, &g, &b, Some(&mask()));
            // f32 rounding of the transformed image bounds the difference.
            assert!(
                (s - base).abs() < 1e-5,
                "gain {gain} offset {offset}: {s} vs {base}"
            );
        }
        assert!((score(Metric::Ncc, &a, &a, None) - 1.0).abs() < 1e-12);
        let neg: Vec<f64> = a.iter().map(|v| -v).collect();
        assert!((score(Metric::Ncc, &neg, &a, None) + 1.0).abs() < 1e-12);
    }

    /// Sobel written as a 3x3 correlation with its kernel matrices.
    fn direct_sobel(a: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let kx = [[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]];
        let ky = [[-1.0, -2.0, -1.0], [0.0, 0.0, 0.0], [1.0, 2.0, 1.0]];
        let (mut gx, mut gy) = (vec![0.0; R * C], vec![0.0; R * C]);
        for r in 1..R - 1 {
            for c in 1..C - 1 {
                for i in 0..3 {
                    for j in 0..3 {
                        let v = a[(r + i - 1) * C + c + j - 1];
                        gx[r * C + c] += kx[i][j] * v;
                        gy[r * C + c] += ky[i][j] * v;
                    }
                }
            }
        }
        (gx, gy)
    }

    #[test]
    fn gradient_ncc_matches_direct_computation() {
        let (a, b) = (image(5), image(6));
        let rd = |x: &[f64]| f32s(x).iter().map(|&v| v as f64).collect::<Vec<_>>();
        let (ax, ay) = direct_sobel(&rd(&a));
        let (bx, by) = direct_sobel(&rd(&b));
        let m = mask();
        // Gradient pixels count where the whole 3x3 window is kept.
        let keep: Vec<bool> = (0..R * C)
            .map(|i| {
                let (r, c) = (i / C, i % C);
                r > 0
                    && c > 0
                    && r < R - 1
                    && c < C - 1
                    && (0..9).all(|k| m[(r + k / 3 - 1) * C + c + k % 3 - 1] > 0.0)
            })
            .collect();
        let want = 0.5 * (direct_ncc(&ax, &bx, &keep) + direct_ncc(&ay, &by, &keep));
        let got = score(Metric::GradNcc, &a, &b, Some(&m));
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        // Invariance: gain and offset.
        let g: Vec<f64> = a.iter().map(|v| 7.0 * v - 3.0).collect();
        assert!((score(Metric::GradNcc, &g, &b, Some(&m)) - got).abs() < 1e-5);
        assert!((score(Metric::GradNcc, &a, &a, None) - 1.0).abs() < 1e-12);
    }

    /// Patch NCC with the same epsilon, each patch summed directly.
    fn direct_patch_mean(a: &[f64], b: &[f64], w: &[f64], size: usize, stride: usize) -> f64 {
        let (ea, eb) = (
            PATCH_EPSILON * variance(a, w),
            PATCH_EPSILON * variance(b, w),
        );
        let (mut sum, mut n) = (0.0, 0);
        for r in (0..=R - size).step_by(stride) {
            for c in (0..=C - size).step_by(stride) {
                let idx: Vec<usize> = (0..size * size)
                    .map(|k| (r + k / size) * C + c + k % size)
                    .collect();
                let sw: f64 = idx.iter().map(|&i| w[i]).sum();
                if sw < 0.5 * (size * size) as f64 {
                    continue;
                }
                let pa = idx.iter().map(|&i| w[i] * a[i]).sum::<f64>() / sw;
                let pb = idx.iter().map(|&i| w[i] * b[i]).sum::<f64>() / sw;
                let cov = idx
                    .iter()
                    .map(|&i| w[i] * (a[i] - pa) * (b[i] - pb))
                    .sum::<f64>()
                    / sw;
                let va = idx.iter().map(|&i| w[i] * (a[i] - pa).powi(2)).sum::<f64>() / sw;
                let vb = idx.iter().map(|&i| w[i] * (b[i] - pb).powi(2)).sum::<f64>() / sw;
                sum += cov / ((va + ea) * (vb + eb)).sqrt();
                n += 1;
            }
        }
        sum / n as f64
    }

    #[test]
    fn multiscale_ncc_matches_direct_computation() {
        let rd = |x: Vec<f64>| f32s(&x).iter().map(|&v| v as f64).collect::<Vec<_>>();
        let (a, b) = (rd(image(7)), rd(image(8)));
        let m = mask();
        let w: Vec<f64> = m.iter().map(|&v| v as f64).collect();
        for (size, stride) in [(13, 1), (8, 3), (5, 5)] {
            let metric = Metric::Mncc {
                patch_px: size,
                stride_px: stride,
                global_weight: 0.3,
            };
            let want = 0.3 * direct_ncc(&a, &b, &keep_of(&m))
                + 0.7 * direct_patch_mean(&a, &b, &w, size, stride);
            let got = score(metric, &a, &b, Some(&m));
            assert!(
                (got - want).abs() < 1e-10,
                "patch {size}/{stride}: {got} vs {want}"
            );
            let g: Vec<f64> = a.iter().map(|v| 0.25 * v + 9.0).collect();
            assert!((score(metric, &g, &b, Some(&m)) - got).abs() < 1e-5);
        }
        // Patches see local misalignment that the global NCC forgives less: a shifted copy
        // loses more under patch NCC than under global NCC.
        let shifted: Vec<f64> = (0..R * C)
            .map(|i| if i % C >= 2 { a[i - 2] } else { a[i] })
            .collect();
        let patch_only = Metric::Mncc {
            patch_px: 9,
            stride_px: 1,
            global_weight: 0.0,
        };
        let drop_patch = 1.0 - score(patch_only, &shifted, &a, None);
        let drop_global = 1.0 - score(Metric::Ncc, &shifted, &a, None);
        assert!(drop_patch > drop_global, "{drop_patch} vs {drop_global}");
    }

    /// The joint histogram with every pixel's weight in every bin computed by the spline (no
    /// four-bin support shortcut), then MI from the definition.
    fn direct_mi(a: &[f64], b: &[f64], w: &[f64], bins: usize) -> f64 {
        let (ta, tb) = (bin_coordinates(a, w, bins), bin_coordinates(b, w, bins));
        let mut h = vec![vec![0.0; bins]; bins];
        for i in 0..a.len() {
            for (p, row) in h.iter_mut().enumerate() {
                for (q, cell) in row.iter_mut().enumerate() {
                    *cell += w[i] * bspline3(p as f64 - ta[i]) * bspline3(q as f64 - tb[i]);
                }
            }
        }
        let total: f64 = h.iter().flatten().sum();
        let pa: Vec<f64> = h.iter().map(|r| r.iter().sum::<f64>() / total).collect();
        let pb: Vec<f64> = (0..bins)
            .map(|q| h.iter().map(|r| r[q]).sum::<f64>() / total)
            .collect();
        let mut mi = 0.0;
        for p in 0..bins {
            for q in 0..bins {
                let pj = h[p][q] / total;
                if pj > 0.0 {
                    mi += pj * (pj / (pa[p] * pb[q])).ln();
                }
            }
        }
        mi
    }

    #[test]
    fn mutual_information_matches_direct_computation() {
        let rd = |x: Vec<f64>| f32s(&x).iter().map(|&v| v as f64).collect::<Vec<_>>();
        let (a, b) = (rd(image(9)), rd(image(10)));
        let m = mask();
        let w: Vec<f64> = m.iter().map(|&v| v as f64).collect();
        for bins in [8, 32] {
            let got = score(
                Metric::Mi {
                    bins,
                    normalized: false,
                },
                &a,
                &b,
                Some(&m),
            );
            let want = direct_mi(&a, &b, &w, bins);
            assert!((got - want).abs() < 1e-10, "{bins} bins: {got} vs {want}");
        }
        // NMI of an image with itself is 2 only without the Parzen blur; with it, MI(a, a) is
        // the largest MI with anything (checked against a related image and noise).
        let mi = |x: &[f64], y: &[f64]| score(Metric::MI, x, y, None);
        let self_mi = mi(&a, &a);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let noise: Vec<f64> = (0..R * C).map(|_| rng.random::<f64>()).collect();
        assert!(self_mi > mi(&b, &a) && mi(&b, &a) > mi(&noise, &a) * 2.0);
        let nmi = score(
            Metric::Mi {
                bins: 32,
                normalized: true,
            },
            &a,
            &a,
            None,
        );
        assert!(nmi > 1.0 && nmi <= 2.0, "{nmi}");
    }

    #[test]
    fn mutual_information_invariances() {
        let (a, b) = (image(12), image(13));
        let m = mask();
        let mi = |x: &[f64]| score(Metric::MI, x, &b, Some(&m));
        let base = mi(&a);
        // Gain (either sign) and offset move every value to the same bin coordinate (negative
        // gain mirrors them, and the spline is symmetric): equal to f32 rounding.
        for (gain, offset) in [(4.0, 2.0), (-1.0, 0.0), (-0.3, 50.0)] {
            let g: Vec<f64> = a.iter().map(|v| gain * v + offset).collect();
            assert!(
                (mi(&g) - base).abs() < 1e-4 * base,
                "gain {gain}: {} vs {base}",
                mi(&g)
            );
        }
        // A nonlinear monotone map keeps the order of the values (the true MI would not move
        // at all) but not their spacing: the histogram resolves values to about range / bins,
        // and a map that squeezes the populated part of the range into few bins (the cube
        // crowds the dark 60% of these pixels into the lowest bins) merges values the bins
        // told apart, while one that spreads them (sqrt, log) loses little. Measured on this
        // image (32 bins): sqrt 0.1%, log1p 1.4%, exp(v) 4.9%, v^1.5 8.9%, exp(2v) 13.5%,
        // v^3 36.9%; each bound is about 1.5x its measurement. What registration needs holds
        // for every map: the aligned image still scores above a misaligned one, and far
        // above a shuffled one (4% of the MI).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(14);
        let mut shuffled = a.clone();
        for i in (1..shuffled.len()).rev() {
            shuffled.swap(i, rng.random_range(0..=i));
        }
        let noise_mi = mi(&shuffled);
        assert!(noise_mi < 0.1 * base, "{noise_mi} vs {base}");
        let shift = |x: &[f64]| -> Vec<f64> {
            (0..R * C)
                .map(|i| if i % C >= 2 { x[i - 2] } else { x[i] })
                .collect()
        };
        for (name, f, bound) in [
            ("sqrt", (|v: f64| v.sqrt()) as fn(f64) -> f64, 0.01),
            ("log1p", |v: f64| v.ln_1p(), 0.02),
            ("exp(v)", |v: f64| v.exp(), 0.075),
            ("v^1.5", |v: f64| v.powf(1.5), 0.13),
            ("exp(2v)", |v: f64| (2.0 * v).exp(), 0.2),
            ("v^3", |v: f64| v.powi(3), 0.55),
        ] {
            let g: Vec<f64> = a.iter().map(|&v| f(v)).collect();
            let rel = (mi(&g) - base).abs() / base;
            assert!(rel < bound, "{name}: MI moved by {:.1}%", 100.0 * rel);
            assert!(mi(&g) > mi(&shift(&g)) && mi(&g) > 5.0 * noise_mi, "{name}");
        }
    }

    #[test]
    fn bad_targets_and_parameters_are_named() {
        let a = f32s(&image(15));
        let mut nan = a.clone();
        nan[3 * C + 5] = f32::NAN;
        let err = Prepared::new(Metric::Ncc, &nan, R, C, None).unwrap_err();
        assert!(
            matches!(err, MetricError::NotFinite { row: 3, col: 5, .. }),
            "{err}"
        );
        let flat = vec![2.5f32; R * C];
        for metric in [Metric::Ncc, Metric::GradNcc, Metric::MNCC, Metric::MI] {
            let err = Prepared::new(metric, &flat, R, C, None).unwrap_err();
            assert!(
                err.to_string().contains("constant"),
                "{}: {err}",
                metric.name()
            );
        }
        // Constant where the mask keeps it, varying only under the mask: still constant.
        let m = mask();
        let hidden: Vec<f32> = m.iter().map(|&w| if w > 0.0 { 1.0 } else { 9.0 }).collect();
        assert!(matches!(
            Prepared::new(Metric::Ncc, &hidden, R, C, Some(&m)),
            Err(MetricError::Constant { .. })
        ));
        let err = Prepared::new(Metric::Ncc, &a, R, C + 1, None).unwrap_err();
        assert!(matches!(err, MetricError::Shape { .. }), "{err}");
        let err = Prepared::new(Metric::Ncc, &a, R, C, Some(&m[1..])).unwrap_err();
        assert!(err.to_string().starts_with("mask holds"), "{err}");
        let mut bad = m.clone();
        bad[7] = -1.0;
        assert!(matches!(
            Prepared::new(Metric::Ncc, &a, R, C, Some(&bad)),
            Err(MetricError::BadWeight { row: 0, col: 7, .. })
        ));
        let none = vec![0.0f32; R * C];
        assert!(matches!(
            Prepared::new(Metric::Ncc, &a, R, C, Some(&none)),
            Err(MetricError::TooFewPixels { kept: 0, .. })
        ));
        let big = Metric::Mncc {
            patch_px: 100,
            stride_px: 1,
            global_weight: 0.5,
        };
        let err = Prepared::new(big, &a, R, C, None).unwrap_err();
        assert!(err.to_string().contains("`patch_px`"), "{err}");
        let err = Prepared::new(
            Metric::Mi {
                bins: 2,
                normalized: false,
            },
            &a,
            R,
            C,
            None,
        )
        .unwrap_err();
        assert!(err.to_string().contains("`bins`"), "{err}");
        // A rendered image with NaN, or of the wrong size, is refused; an empty one scores 0.
        let p = Prepared::new(Metric::Ncc, &a, R, C, None).unwrap();
        assert!(matches!(p.score(&nan), Err(MetricError::NotFinite { .. })));
        assert!(matches!(p.score(&a[1..]), Err(MetricError::Shape { .. })));
        assert_eq!(p.score(&vec![0.0; R * C]).unwrap(), 0.0);
        assert!(!p.overlaps(&vec![0.0; R * C]) && p.overlaps(&a));
    }
}
