//! A target: an X-ray image, the view it was taken from, and an optional mask; and the
//! detector pyramid (coarser targets for the early stages).
//!
//! Intensity convention: a target is bright where attenuation is high, as a DRR's line integral
//! is (log domain: -ln(I / I0)). Gain and offset do not matter to any metric, so a log image
//! of any scale works as it is; an image bright where the beam got through is inverted, and a
//! linear detector signal is taken to the log, when it is read (see `image2d::Intensity`).

use super::error::RegisterError;
use super::metric::{Metric, Prepared};
use crate::geometry::{Projection, add, scale};
use crate::render::Image;

#[derive(Clone, Debug)]
pub struct Target {
    /// Row-major, row 0 at the detector's top row (as [`Image`]).
    pub image: Image,
    /// The view: the image's pixel (r, c) is the projection's pixel (r, c).
    pub projection: Projection,
    /// Per-pixel weights in [0, 1] (0: ignore the pixel), None: every pixel counts.
    pub mask: Option<Vec<f32>>,
}

impl Target {
    pub fn new(image: Image, projection: Projection) -> Target {
        Target {
            image,
            projection,
            mask: None,
        }
    }

    /// Weights in [0, 1], one per pixel.
    pub fn with_mask(mut self, weights: Vec<f32>) -> Target {
        self.mask = Some(weights);
        self
    }

    /// Keeps the pixels where `keep` is true.
    pub fn with_bool_mask(self, keep: &[bool]) -> Target {
        let w = keep.iter().map(|&k| k as u8 as f32).collect();
        self.with_mask(w)
    }

    /// Checks the target as `targets[index]` and sets `metric` up for it.
    pub fn prepare(&self, index: usize, metric: Metric) -> Result<Prepared, RegisterError> {
        let p = &self.projection;
        p.validate().map_err(|e| RegisterError::Projection {
            index,
            message: e.to_string(),
        })?;
        let size = |field, rows, cols| RegisterError::TargetSize {
            index,
            field,
            rows,
            cols,
            detector_rows: p.rows,
            detector_cols: p.cols,
        };
        let (rows, cols) = (self.image.rows, self.image.cols);
        if (rows, cols) != (p.rows, p.cols) {
            return Err(size("image", rows, cols));
        }
        if let Some(m) = &self.mask {
            if m.len() != rows * cols {
                return Err(RegisterError::Target {
                    index,
                    field: "mask",
                    source: super::metric::MetricError::Shape {
                        what: "mask",
                        len: m.len(),
                        rows,
                        cols,
                    },
                });
            }
        }
        Prepared::new(metric, &self.image.data, rows, cols, self.mask.as_deref()).map_err(
            |source| {
                let field = match source {
                    super::metric::MetricError::BadWeight { .. }
                    | super::metric::MetricError::TooFewPixels { .. } => "mask",
                    super::metric::MetricError::Parameter { .. } => "metric",
                    _ => "image",
                };
                RegisterError::Target {
                    index,
                    field,
                    source,
                }
            },
        )
    }

    /// The target on a detector `factor` times coarser: each pixel the mean of a factor x
    /// factor block, its weight the block's least (a block with a masked pixel is masked, so
    /// no masked value reaches a metric through a mean), rows and columns that do not fill a
    /// block dropped, and the projection's pixel lattice scaled to match (a view change: the
    /// volume is not touched).
    pub fn coarsened(&self, factor: usize) -> Target {
        let f = factor.max(1);
        if f == 1 {
            return self.clone();
        }
        let (rows, cols) = (self.image.rows / f, self.image.cols / f);
        let src = self.image.cols;
        let blocks = |data: &[f32], reduce: &dyn Fn(&mut dyn Iterator<Item = f32>) -> f32| {
            let mut out = Vec::with_capacity(rows * cols);
            for r in 0..rows {
                for c in 0..cols {
                    let mut block = (0..f * f).map(|k| data[(r * f + k / f) * src + c * f + k % f]);
                    out.push(reduce(&mut block));
                }
            }
            out
        };
        let mean = |b: &mut dyn Iterator<Item = f32>| {
            (b.map(|v| v as f64).sum::<f64>() / (f * f) as f64) as f32
        };
        let least = |b: &mut dyn Iterator<Item = f32>| b.fold(f32::INFINITY, f32::min);
        Target {
            image: Image {
                rows,
                cols,
                data: blocks(&self.image.data, &mean),
                ..self.image.clone()
            },
            projection: coarsened_projection(&self.projection, f),
            mask: self.mask.as_deref().map(|m| blocks(m, &least)),
        }
    }
}

/// Why a mask cannot weight its target (the caller names the mask and the target).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum MaskError {
    #[error("{}x{} pixels, its target{} is {}x{}", mask[0], mask[1], named(target_name), target[0], target[1])]
    Shape {
        mask: [usize; 2],
        target: [usize; 2],
        target_name: String,
    },
    #[error(
        "needs finite values and some above 0 (pixels of 0 are ignored, so it would ignore every pixel)"
    )]
    Empty,
    #[error("leaves no pixel of the {}x{} target{}", target[0], target[1], named(target_name))]
    Border {
        target: [usize; 2],
        target_name: String,
    },
}

fn named(name: &str) -> String {
    if name.is_empty() {
        String::new()
    } else {
        format!(" {name}")
    }
}

/// A target's weights, as `drr register --target-mask --mask-border` and `drr.register(masks=,
/// mask_border=)` make them: each mask value over the mask's largest (0 ignores the pixel, the
/// largest counts fully, negatives count as 0), then `border_px` pixels along each edge
/// ignored (a collimator's frame). `mask` is (values, rows, cols); `target` (rows, cols) and
/// `target_name` (for the messages). None where there is neither a mask nor a border.
pub fn mask_weights(
    mask: Option<(&[f32], usize, usize)>,
    target: [usize; 2],
    target_name: &str,
    border_px: usize,
) -> Result<Option<Vec<f32>>, MaskError> {
    let [rows, cols] = target;
    let mut weights = None;
    if let Some((values, mask_rows, mask_cols)) = mask {
        if [mask_rows, mask_cols] != target || values.len() != rows * cols {
            return Err(MaskError::Shape {
                mask: [mask_rows, mask_cols],
                target,
                target_name: target_name.into(),
            });
        }
        let max = values.iter().copied().fold(0f32, f32::max);
        if values.iter().any(|v| !v.is_finite()) || max <= 0.0 {
            return Err(MaskError::Empty);
        }
        weights = Some(values.iter().map(|v| (v / max).clamp(0.0, 1.0)).collect());
    }
    let b = border_px;
    if b > 0 {
        if 2 * b >= rows.min(cols) {
            return Err(MaskError::Border {
                target,
                target_name: target_name.into(),
            });
        }
        let w = weights.get_or_insert_with(|| vec![1.0; rows * cols]);
        for (k, v) in w.iter_mut().enumerate() {
            let (r, c) = (k / cols, k % cols);
            if r < b || c < b || r >= rows - b || c >= cols - b {
                *v = 0.0;
            }
        }
    }
    Ok(weights)
}

/// The projection whose pixel (r, c) is the block of `factor` x `factor` pixels starting at
/// (factor r, factor c): the pitch grows by `factor`, and pixel 0's centre moves to the
/// block's centre.
pub fn coarsened_projection(p: &Projection, factor: usize) -> Projection {
    let f = factor.max(1) as f64;
    let half = (f - 1.0) / 2.0;
    Projection {
        rows: p.rows / factor.max(1),
        cols: p.cols / factor.max(1),
        pixel00_in_world: add(
            p.pixel00_in_world,
            add(
                scale(p.col_step_in_world, half),
                scale(p.row_step_in_world, half),
            ),
        ),
        col_step_in_world: scale(p.col_step_in_world, f),
        row_step_in_world: scale(p.row_step_in_world, f),
        source: p.source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ImageKind;
    use crate::geometry::ConeBeam;

    fn image(rows: usize, cols: usize) -> Image {
        Image {
            rows,
            cols,
            kind: ImageKind::LineIntegral,
            window: None,
            data: (0..rows * cols)
                .map(|i| (i % 7) as f32 + (i / 5) as f32)
                .collect(),
        }
    }

    #[test]
    fn a_coarse_pixel_is_its_block_and_sees_the_blocks_centre() {
        let view = ConeBeam {
            dim: [9, 8],
            detector_size_mm: [90.0, 80.0],
            ..ConeBeam::default()
        };
        let p = view.projection();
        let t = Target::new(image(9, 8), p).with_mask(vec![1.0; 72]);
        let c = t.coarsened(2);
        assert_eq!((c.image.rows, c.image.cols), (4, 4));
        let want =
            (t.image.at(2, 4) + t.image.at(2, 5) + t.image.at(3, 4) + t.image.at(3, 5)) / 4.0;
        assert_eq!(c.image.at(1, 2), want);
        assert_eq!(c.mask.as_ref().unwrap(), &vec![1.0; 16]);
        // One masked fine pixel masks its block (its value reaches no metric through the mean).
        let mut m = vec![1.0; 72];
        m[3 * 8 + 5] = 0.0;
        let masked = Target::new(image(9, 8), p).with_mask(m).coarsened(2);
        let w = masked.mask.unwrap();
        assert_eq!(w[4 + 2], 0.0);
        assert_eq!(w.iter().filter(|&&v| v == 1.0).count(), 15);
        // Coarse pixel (1, 2) is centred between fine pixels (2..4, 4..6).
        let q = c.projection;
        let fine = p.pixel_centre(2.5, 4.5);
        let coarse = q.pixel_centre(1.0, 2.0);
        assert!((0..3).all(|k| (fine[k] - coarse[k]).abs() < 1e-9));
        assert_eq!((q.rows, q.cols), (4, 4));
        assert!(c.prepare(0, Metric::Ncc).is_ok());
    }

    #[test]
    fn a_mask_is_scaled_by_its_largest_value_and_the_border_is_dropped() {
        let mask: Vec<f32> = (0..20).map(|k| if k == 7 { 0.0 } else { 255.0 }).collect();
        let w = mask_weights(Some((&mask, 4, 5)), [4, 5], "t", 0)
            .unwrap()
            .unwrap();
        assert_eq!(w.iter().filter(|&&v| v == 1.0).count(), 19);
        assert_eq!(w[7], 0.0);
        // A 1 px border of a 4x5 target keeps its inner 2x3 pixels.
        let w = mask_weights(None, [4, 5], "t", 1).unwrap().unwrap();
        let kept: Vec<usize> = (0..20).filter(|&k| w[k] == 1.0).collect();
        assert_eq!(kept, vec![6, 7, 8, 11, 12, 13]);
        assert_eq!(w.iter().sum::<f32>(), 6.0);
        let both = mask_weights(Some((&mask, 4, 5)), [4, 5], "t", 1)
            .unwrap()
            .unwrap();
        assert_eq!(both.iter().sum::<f32>(), 5.0);
        assert_eq!(mask_weights(None, [4, 5], "t", 0), Ok(None));
    }

    #[test]
    fn bad_masks_say_why() {
        let err = mask_weights(Some((&[1.0; 6], 2, 3)), [4, 5], "ap.png", 0).unwrap_err();
        assert_eq!(err.to_string(), "2x3 pixels, its target ap.png is 4x5");
        let err = mask_weights(Some((&[0.0; 20], 4, 5)), [4, 5], "", 0).unwrap_err();
        assert_eq!(err, MaskError::Empty);
        let mut nan = vec![1.0; 20];
        nan[3] = f32::NAN;
        let err = mask_weights(Some((&nan, 4, 5)), [4, 5], "", 0).unwrap_err();
        assert_eq!(err, MaskError::Empty);
        let err = mask_weights(None, [4, 5], "ap.png", 2).unwrap_err();
        assert_eq!(err.to_string(), "leaves no pixel of the 4x5 target ap.png");
    }

    #[test]
    fn bad_targets_name_their_field() {
        let p = ConeBeam {
            dim: [8, 8],
            ..ConeBeam::default()
        }
        .projection();
        let err = Target::new(image(8, 6), p)
            .prepare(2, Metric::Ncc)
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "targets[2].image is 8x6 pixels but its projection's detector is 8x8"
        );
        let err = Target::new(image(8, 8), p)
            .with_mask(vec![1.0; 10])
            .prepare(0, Metric::Ncc)
            .unwrap_err();
        assert!(
            err.to_string()
                .starts_with("targets[0].mask: mask holds 10 values"),
            "{err}"
        );
        let mut nan = image(8, 8);
        nan.data[9] = f32::NAN;
        let err = Target::new(nan, p).prepare(1, Metric::Ncc).unwrap_err();
        assert_eq!(
            err.to_string(),
            "targets[1].image: target pixel (1, 1) is NaN (not finite)"
        );
        let mut flat = image(8, 8);
        flat.data.fill(3.0);
        let err = Target::new(flat, p)
            .prepare(0, Metric::GradNcc)
            .unwrap_err();
        assert!(
            err.to_string()
                .starts_with("targets[0].image: target is constant"),
            "{err}"
        );
        let mut bad = p;
        bad.col_step_in_world = [0.0; 3];
        let err = Target::new(image(8, 8), bad)
            .prepare(0, Metric::Ncc)
            .unwrap_err();
        assert!(
            err.to_string().starts_with("targets[0].projection: "),
            "{err}"
        );
    }
}
