//! Registration errors: bad input names the field (`targets[1].mask`, `stages[0].level`); a
//! failed render keeps its source.

use super::metric::MetricError;
use crate::render::DrrError;

#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error("targets: none given; a registration needs at least one target image")]
    NoTargets,
    /// The image (or mask) is not the size of its projection's detector.
    #[error(
        "targets[{index}].{field} is {rows}x{cols} pixels but its projection's detector is {detector_rows}x{detector_cols}"
    )]
    TargetSize {
        index: usize,
        field: &'static str,
        rows: usize,
        cols: usize,
        detector_rows: usize,
        detector_cols: usize,
    },
    #[error("targets[{index}].projection: {message}")]
    Projection { index: usize, message: String },
    /// The target cannot be compared with anything: NaN, constant on its mask, a bad mask.
    #[error("targets[{index}].{field}: {source}")]
    Target {
        index: usize,
        field: &'static str,
        source: MetricError,
    },
    /// The DRR at the initial pose is empty (constant) where the target's mask keeps pixels.
    #[error(
        "initial_pose: the DRR of targets[{index}] is empty where its mask keeps pixels, so the volume is not in that view; check initial_pose and targets[{index}].projection"
    )]
    NoOverlap { index: usize },
    #[error("{field}: {message}")]
    Parameter { field: String, message: String },
    /// A renderer handed back the wrong number or shape of images.
    #[error("renderer for stages[{stage}]: {message}")]
    Renderer { stage: usize, message: String },
    #[error("rendering failed: {0}")]
    Render(#[from] DrrError),
}

impl RegisterError {
    pub(crate) fn parameter(field: impl Into<String>, message: impl Into<String>) -> Self {
        RegisterError::Parameter {
            field: field.into(),
            message: message.into(),
        }
    }
}
