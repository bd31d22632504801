//! CT volumes: voxels on a grid placed in the world (LPS, mm) by an affine map.

use std::any::Any;
use std::sync::Arc;

use crate::geometry::{Affine, Vec3};

/// Attenuation of water at an effective energy of about 70 keV, 1/mm: NIST XCOM gives 0.2059
/// cm^2/g at 60 keV and 0.1837 at 80 keV; log-log interpolation gives 0.194 at 70 keV.
/// (plastimatch uses 0.022 /mm, water at 50 keV.) The default of [`Volume::mu_from_hu`]'s
/// callers.
pub const MU_WATER_PER_MM: f32 = 0.0194;

/// Voxel values, shared by every clone: a `Vec` drr owns, or memory an embedder lends (the
/// Python package's NumPy arrays), so that a volume made from an array is not copied.
#[derive(Clone)]
pub struct Voxels {
    /// Keeps the memory at `ptr` alive and unchanged (never read: held for its drop).
    _owner: Arc<dyn Any + Send + Sync>,
    ptr: *const f32,
    len: usize,
}

// SAFETY: the voxels are read only, and `owner` (Send + Sync) keeps them alive.
unsafe impl Send for Voxels {}
unsafe impl Sync for Voxels {}

impl Voxels {
    /// Voxels in memory that `owner` keeps alive: `len` floats at `ptr`, voxel (x, y, z) at
    /// `x + dims[0] * (y + dims[1] * z)`.
    ///
    /// # Safety
    /// The memory must stay valid, aligned and unwritten for as long as `owner` lives.
    pub unsafe fn lent(owner: Arc<dyn Any + Send + Sync>, ptr: *const f32, len: usize) -> Voxels {
        Voxels {
            _owner: owner,
            ptr,
            len,
        }
    }

    pub fn as_slice(&self) -> &[f32] {
        if self.len == 0 {
            return &[];
        }
        // SAFETY: `owner` keeps `len` floats at `ptr` alive and unwritten (see `lent`).
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }

    /// Whether both share the same memory (a clone, or a volume made from another's voxels).
    pub fn same_memory(&self, other: &Voxels) -> bool {
        std::ptr::eq(self.ptr, other.ptr) && self.len == other.len
    }
}

impl From<Vec<f32>> for Voxels {
    fn from(v: Vec<f32>) -> Voxels {
        // The Vec's heap buffer does not move while the Arc holds it.
        let (ptr, len) = (v.as_ptr(), v.len());
        Voxels {
            _owner: Arc::new(v),
            ptr,
            len,
        }
    }
}

impl std::ops::Deref for Voxels {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        self.as_slice()
    }
}

impl AsRef<[f32]> for Voxels {
    fn as_ref(&self) -> &[f32] {
        self.as_slice()
    }
}

impl PartialEq for Voxels {
    fn eq(&self, other: &Voxels) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl std::fmt::Debug for Voxels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.as_slice().fmt(f)
    }
}

/// What voxel values mean.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Units {
    /// Hounsfield units: -1000 air, 0 water.
    Hounsfield,
    /// Linear attenuation coefficient, 1/mm.
    MuPerMm,
}

#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum VolumeError {
    #[error("volume field `{field}`: {message}")]
    Field {
        field: &'static str,
        message: String,
    },
}

fn field(field: &'static str, message: impl Into<String>) -> VolumeError {
    VolumeError::Field {
        field,
        message: message.into(),
    }
}

/// Where a voxel grid sits in the world: dims, spacing, origin and direction, without data.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub dims: [usize; 3],
    pub spacing_mm: [f64; 3],
    /// World position of the centre of voxel (0, 0, 0).
    pub origin_mm: Vec3,
    /// Columns are the world directions of the index axes.
    pub direction: [[f64; 3]; 3],
}

impl Grid {
    /// Voxel index -> world mm: origin + direction * diag(spacing) * index.
    pub fn world_from_index(&self) -> Affine {
        let mut m = [[0.0; 3]; 3];
        for (r, row) in m.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.direction[r][c] * self.spacing_mm[c];
            }
        }
        Affine {
            m,
            t: self.origin_mm,
        }
    }

    /// World position of the grid's centre.
    pub fn centre_mm(&self) -> Vec3 {
        let c = [0, 1, 2].map(|k| (self.dims[k] as f64 - 1.0) / 2.0);
        self.world_from_index().apply(c)
    }

    /// Length of the grid's diagonal, mm.
    pub fn diagonal_mm(&self) -> f64 {
        (0..3)
            .map(|k| (self.dims[k] as f64 * self.spacing_mm[k]).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    pub fn min_spacing_mm(&self) -> f64 {
        self.spacing_mm
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
    }

    /// The grid of voxels `factor` times larger: coarse voxel J covers fine voxels
    /// [factor J, factor J + factor), so its centre is at fine index factor J + (factor - 1)/2.
    pub fn coarsened(&self, factor: usize) -> Grid {
        let f = factor.max(1);
        let shift = (f as f64 - 1.0) / 2.0;
        Grid {
            dims: self.dims.map(|d| d.div_ceil(f)),
            spacing_mm: self.spacing_mm.map(|s| s * f as f64),
            origin_mm: self.world_from_index().apply([shift; 3]),
            direction: self.direction,
        }
    }
}

/// A volume: `data[x + dims[0] * (y + dims[1] * z)]` is voxel (x, y, z).
#[derive(Clone, Debug)]
pub struct Volume {
    pub dims: [usize; 3],
    pub spacing_mm: [f64; 3],
    /// World position of the centre of voxel (0, 0, 0).
    pub origin_mm: Vec3,
    /// Columns are the world directions of the index axes (unit vectors).
    pub direction: [[f64; 3]; 3],
    pub units: Units,
    pub data: Voxels,
}

impl Volume {
    /// Checks shape, spacing and data; NaN and infinite voxels are rejected (they would poison
    /// every ray through them).
    pub fn new(
        dims: [usize; 3],
        spacing_mm: [f64; 3],
        origin_mm: Vec3,
        direction: [[f64; 3]; 3],
        units: Units,
        data: Vec<f32>,
    ) -> Result<Volume, VolumeError> {
        Volume::with_voxels(dims, spacing_mm, origin_mm, direction, units, data.into())
    }

    /// As [`Volume::new`], over voxels that may be lent (see [`Voxels::lent`]).
    pub fn with_voxels(
        dims: [usize; 3],
        spacing_mm: [f64; 3],
        origin_mm: Vec3,
        direction: [[f64; 3]; 3],
        units: Units,
        data: Voxels,
    ) -> Result<Volume, VolumeError> {
        if dims.contains(&0) {
            return Err(field("dims", format!("{dims:?} has a zero size")));
        }
        let count = dims
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| field("dims", format!("{dims:?} overflows")))?;
        if data.len() != count {
            return Err(field(
                "data",
                format!("{} voxels for dims {dims:?} ({count} expected)", data.len()),
            ));
        }
        for (k, s) in spacing_mm.iter().enumerate() {
            if !(s.is_finite() && *s > 0.0) {
                return Err(field(
                    "spacing_mm",
                    format!("axis {k} spacing {s} must be positive and finite"),
                ));
            }
        }
        if origin_mm.iter().any(|v| !v.is_finite()) {
            return Err(field("origin_mm", format!("{origin_mm:?} is not finite")));
        }
        let v = Volume {
            dims,
            spacing_mm,
            origin_mm,
            direction,
            units,
            data,
        };
        if v.world_from_index().inverse().is_none() {
            return Err(field("direction", format!("{direction:?} is singular")));
        }
        if let Some(i) = v.data.iter().position(|x| !x.is_finite()) {
            let (x, y, z) = (
                i % dims[0],
                (i / dims[0]) % dims[1],
                i / (dims[0] * dims[1]),
            );
            return Err(field(
                "data",
                format!("voxel ({x}, {y}, {z}) is {} (not finite)", v.data[i]),
            ));
        }
        Ok(v)
    }

    pub fn identity_direction() -> [[f64; 3]; 3] {
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    }

    /// The volume converted from HU to attenuation: mu = mu_water (1 + HU / 1000), clamped at 0.
    pub fn mu_from_hu(&self, mu_water_per_mm: f32) -> Volume {
        let data: Vec<f32> = self
            .data
            .iter()
            .map(|&h| 0f32.max(mu_water_per_mm * (1.0 + h / 1000.0)))
            .collect();
        Volume {
            data: data.into(),
            units: Units::MuPerMm,
            ..self.clone()
        }
    }

    pub fn voxel_count(&self) -> usize {
        self.dims.iter().product()
    }

    pub fn at(&self, x: usize, y: usize, z: usize) -> f32 {
        self.data[x + self.dims[0] * (y + self.dims[1] * z)]
    }

    pub fn grid(&self) -> Grid {
        Grid {
            dims: self.dims,
            spacing_mm: self.spacing_mm,
            origin_mm: self.origin_mm,
            direction: self.direction,
        }
    }

    /// Voxel index -> world mm: origin + direction * diag(spacing) * index.
    pub fn world_from_index(&self) -> Affine {
        self.grid().world_from_index()
    }

    pub fn index_from_world(&self) -> Affine {
        self.world_from_index()
            .inverse()
            .expect("checked at construction")
    }

    /// World position of the volume's centre.
    pub fn centre_mm(&self) -> Vec3 {
        let c = [
            (self.dims[0] as f64 - 1.0) / 2.0,
            (self.dims[1] as f64 - 1.0) / 2.0,
            (self.dims[2] as f64 - 1.0) / 2.0,
        ];
        self.world_from_index().apply(c)
    }

    /// Length of the volume's diagonal, mm.
    pub fn diagonal_mm(&self) -> f64 {
        (0..3)
            .map(|k| (self.dims[k] as f64 * self.spacing_mm[k]).powi(2))
            .sum::<f64>()
            .sqrt()
    }
}
