//! Memory the engine allocates: buffers and 3D images, on the host or a device.

use serde::Serialize;

use crate::device::Placement;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct ResourceId(pub usize);

/// Texel formats the engine allocates for 3D images. Each is one that both linear filtering
/// and PoCL's software sampler handle correctly (see README: PoCL quirks).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum ImageFormat {
    /// One 32-bit float channel.
    R32F,
    /// One 16-bit unsigned normalised channel (reads as value / 65535).
    R16Unorm,
    /// One 16-bit signed normalised channel (reads as max(value / 32767, -1)).
    R16Snorm,
    /// Four half-float channels; only `.x` carries data. (`CL_R` + half reads garbage on PoCL 3.1.)
    Rgba16F,
    /// One half-float channel: fine on GPUs; PoCL 3.1 reads garbage from it.
    R16F,
}

impl ImageFormat {
    pub fn texel_bytes(self) -> usize {
        match self {
            ImageFormat::R32F => 4,
            ImageFormat::R16Unorm | ImageFormat::R16Snorm | ImageFormat::R16F => 2,
            ImageFormat::Rgba16F => 8,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum MemDesc {
    Buffer {
        bytes: usize,
    },
    /// dims are (x, y, z) = (width, height, depth), x fastest in memory.
    Image3d {
        dims: [usize; 3],
        format: ImageFormat,
    },
}

impl MemDesc {
    pub fn buffer_f32(count: usize) -> MemDesc {
        MemDesc::Buffer { bytes: count * 4 }
    }

    pub fn bytes(&self) -> usize {
        match *self {
            MemDesc::Buffer { bytes } => bytes,
            MemDesc::Image3d { dims, format } => dims[0] * dims[1] * dims[2] * format.texel_bytes(),
        }
    }

    pub fn is_image(&self) -> bool {
        matches!(self, MemDesc::Image3d { .. })
    }
}

/// A resource in a plan: what it is, where it lives, and whether it outlives a frame.
#[derive(Clone, Debug, Serialize)]
pub struct ResourceDecl {
    pub id: ResourceId,
    /// `instance.port`, e.g. `march[2].tile`.
    pub label: String,
    pub placement: Placement,
    pub desc: MemDesc,
}

/// Host memory with 8-byte alignment so it can be viewed as `[f32]`, `[f64]` or `[i16]`.
#[derive(Clone, Debug, Default)]
pub struct HostBuf {
    words: Vec<u64>,
    len: usize,
}

impl HostBuf {
    pub fn zeroed(len: usize) -> HostBuf {
        HostBuf {
            words: vec![0; len.div_ceil(8)],
            len,
        }
    }

    pub fn from_bytes(bytes: &[u8]) -> HostBuf {
        let mut b = HostBuf::zeroed(bytes.len());
        b.bytes_mut().copy_from_slice(bytes);
        b
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn bytes(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }

    pub fn bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut(&mut self.words)[..self.len]
    }
}
