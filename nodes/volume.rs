//! CT volumes: voxels on a grid placed in the world (LPS, mm) by an affine map.

use std::sync::Arc;

use crate::geometry::{Affine, Vec3};

/// Attenuation of water at an effective energy of about 70 keV, 1/mm: NIST XCOM gives 0.2059
/// cm^2/g at 60 keV and 0.1837 at 80 keV; log-log interpolation gives 0.194 at 70 keV.
/// (plastimatch uses 0.022 /mm, water at 50 keV.) The default of [`Volume::mu_from_hu`]'s
/// callers.
pub const MU_WATER_PER_MM: f32 = 0.0194;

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
    pub data: Arc<Vec<f32>>,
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
            data: Arc::new(data),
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
        let data = self
            .data
            .iter()
            .map(|&h| 0f32.max(mu_water_per_mm * (1.0 + h / 1000.0)))
            .collect();
        Volume {
            data: Arc::new(data),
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
