//! How a brick's voxels are stored on the device: the `storage` of a [`super::RayMarch`], which
//! the occupancy's solid blocks and the march's kernels both depend on.

use drr_engine::ImageFormat;
use serde::{Deserialize, Serialize};

/// How a brick's voxels are stored on the device (memory against precision).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Storage {
    /// 32-bit floats.
    #[default]
    F32,
    /// 16-bit integers scaled to the brick's largest |value| (relative error 1/65534 of it).
    I16,
    /// 16-bit floats (relative error 1/2048 of each value).
    F16,
}

impl Storage {
    pub(crate) fn define(self) -> &'static str {
        match self {
            Storage::F32 => "0",
            Storage::I16 => "1",
            Storage::F16 => "2",
        }
    }
    pub fn bytes(self) -> usize {
        match self {
            Storage::F32 => 4,
            _ => 2,
        }
    }
    pub(crate) fn image_format(self) -> ImageFormat {
        match self {
            Storage::F32 => ImageFormat::R32F,
            Storage::I16 => ImageFormat::R16Snorm,
            Storage::F16 => ImageFormat::R16F,
        }
    }

    /// The smallest value that is still nonzero once stored, with a margin, in a brick whose
    /// largest |value| is `largest`.
    pub fn smallest_nonzero(self, largest: f32) -> f32 {
        match self {
            Storage::F32 => 1e-30,
            Storage::I16 => largest / 32767.0 * 1.01,
            Storage::F16 => 6.2e-5,
        }
    }
}
