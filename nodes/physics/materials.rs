//! Material decomposition of a CT volume: every voxel gets one of M <= 4 materials and a density
//! (g/cm³), stored as an M-channel brick, float4 per voxel, as the march will sample it.
//!
//! Defaults, from DeepDRR (Unberath et al., MICCAI 2018; `deepdrr.load_dicom`, citing Schneider
//! et al. and Buzug's *Computed Tomography*): air for HU <= -800, soft tissue for -800 < HU <= 350,
//! bone above; density from DeepDRR's two-line fit to Schneider, Pedroni & Lomax (Phys Med Biol 41
//! (1996) 111) calibration points, ρ = max(0, min(1.030 + 0.001029 HU, 1.030 + 0.0005886 HU)).

use super::error::PhysicsError;
use crate::volume::{Grid, Units, Volume};

/// At most this many materials: one float4 per voxel.
pub const MAX_MATERIALS: usize = 4;

/// DeepDRR's thresholds (HU, upper bounds inclusive): air, soft tissue, bone.
pub const DEEPDRR_THRESHOLDS_HU: [f32; 2] = [-800.0, 350.0];

/// The materials DeepDRR's thresholds separate, by built-in name.
pub const DEEPDRR_MATERIALS: [&str; 3] = ["air", "soft_tissue", "bone_cortical"];

/// Density from HU: piecewise linear through `points` (HU ascending, g/cm³), extended linearly
/// beyond the end points and clamped at 0.
#[derive(Clone, Debug, PartialEq)]
pub struct DensityModel {
    points: Vec<(f64, f64)>,
}

impl DensityModel {
    pub fn new(points: Vec<(f64, f64)>) -> Result<DensityModel, PhysicsError> {
        if points.len() < 2 {
            return Err(PhysicsError::field(
                "density_points",
                format!(
                    "{} points; a piecewise linear model needs two",
                    points.len()
                ),
            ));
        }
        let finite = points.iter().all(|p| p.0.is_finite() && p.1.is_finite());
        if !finite || points.windows(2).any(|w| w[1].0 <= w[0].0) {
            return Err(PhysicsError::field(
                "density_points",
                format!("HU must be finite and ascending: {points:?}"),
            ));
        }
        Ok(DensityModel { points })
    }

    /// ρ = ρ_water (1 + HU/1000), the definition of HU: with a material of μ/ρ = μ_water/ρ_water
    /// this is exactly `HuToMu`.
    pub fn linear() -> DensityModel {
        DensityModel {
            points: vec![(-1000.0, 0.0), (0.0, 1.0)],
        }
    }

    /// DeepDRR's fit to Schneider et al. (1996): -1000 HU 0.001, 0 HU 1.030, slope 0.0005886 per
    /// HU above 0 (the two lines of `conv_hu_to_density` meet at 0 HU).
    pub fn schneider() -> DensityModel {
        DensityModel {
            points: vec![
                (-1000.0, 1.030 - 1.029),
                (0.0, 1.030),
                (1000.0, 1.030 + 0.5886),
            ],
        }
    }

    /// g/cm³ at `hu`.
    pub fn density(&self, hu: f64) -> f64 {
        let p = &self.points;
        let k = p.partition_point(|q| q.0 <= hu).clamp(1, p.len() - 1);
        let (a, b) = (p[k - 1], p[k]);
        (a.1 + (hu - a.0) * (b.1 - a.1) / (b.0 - a.0)).max(0.0)
    }
}

/// One label of a label volume.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LabelEntry {
    pub label: i32,
    /// Index into the material list.
    pub material: usize,
    /// `None`: from the voxel's HU by the density model; `Some`: this density, g/cm³.
    pub density_g_cm3: Option<f64>,
}

/// Per-voxel partial densities of M materials, g/cm³: voxel v's material m holds its density,
/// the other channels 0. `data[x + dims[0] * (y + dims[1] * z)][m]`, channels beyond M are 0.
#[derive(Clone, Debug, PartialEq)]
pub struct MaterialVolume {
    pub grid: Grid,
    pub channels: usize,
    pub data: Vec<[f32; 4]>,
}

impl MaterialVolume {
    /// Channel m as a scalar volume (values g/cm³), for the line-integral references. Its units
    /// say `MuPerMm` only in the sense "integrate as is, no HU conversion".
    pub fn channel(&self, m: usize) -> Volume {
        let g = self.grid;
        Volume::new(
            g.dims,
            g.spacing_mm,
            g.origin_mm,
            g.direction,
            Units::MuPerMm,
            self.data.iter().map(|v| v[m]).collect(),
        )
        .expect("the grid came from a valid volume")
    }

    /// The material (channel) of voxel i and its density, `None` where every channel is 0.
    pub fn voxel(&self, i: usize) -> Option<(usize, f32)> {
        let v = self.data[i];
        (0..self.channels).find(|&m| v[m] != 0.0).map(|m| (m, v[m]))
    }
}

fn check_hu(hu: &Volume) -> Result<(), PhysicsError> {
    if hu.units != Units::Hounsfield {
        return Err(PhysicsError::field(
            "volume",
            format!(
                "{:?} voxels; materials come from Hounsfield units",
                hu.units
            ),
        ));
    }
    Ok(())
}

/// Materials from HU thresholds: material k for HU <= `upper_hu[k]`, the last material above
/// every bound (M - 1 ascending bounds for M materials).
pub fn from_thresholds(
    hu: &Volume,
    upper_hu: &[f32],
    density: &DensityModel,
) -> Result<MaterialVolume, PhysicsError> {
    check_hu(hu)?;
    let channels = upper_hu.len() + 1;
    if channels > MAX_MATERIALS {
        return Err(PhysicsError::field(
            "thresholds_hu",
            format!(
                "{} bounds make {channels} materials; at most {MAX_MATERIALS}",
                upper_hu.len()
            ),
        ));
    }
    if upper_hu.iter().any(|t| !t.is_finite()) || upper_hu.windows(2).any(|w| w[1] <= w[0]) {
        return Err(PhysicsError::field(
            "thresholds_hu",
            format!("{upper_hu:?} must be finite and ascending"),
        ));
    }
    let data = hu
        .data
        .iter()
        .map(|&h| {
            let m = upper_hu.partition_point(|&t| t < h);
            let mut v = [0f32; 4];
            v[m] = density.density(h as f64) as f32;
            v
        })
        .collect();
    Ok(MaterialVolume {
        grid: hu.grid(),
        channels,
        data,
    })
}

/// Materials from a label volume on the CT's grid. `hu` is needed where an entry takes its
/// density from HU; every label present must be in the table.
pub fn from_labels(
    labels: &Volume,
    hu: Option<&Volume>,
    table: &[LabelEntry],
    channels: usize,
    density: &DensityModel,
) -> Result<MaterialVolume, PhysicsError> {
    if !(1..=MAX_MATERIALS).contains(&channels) {
        return Err(PhysicsError::field(
            "materials",
            format!("{channels} materials; 1 to {MAX_MATERIALS}"),
        ));
    }
    for e in table {
        if e.material >= channels {
            return Err(PhysicsError::field(
                "labels",
                format!(
                    "label {} names material {} of {channels}",
                    e.label, e.material
                ),
            ));
        }
        if let Some(d) = e.density_g_cm3
            && !(d.is_finite() && d >= 0.0)
        {
            return Err(PhysicsError::field(
                "labels",
                format!(
                    "label {} density {d} g/cm³ must be finite and >= 0",
                    e.label
                ),
            ));
        }
        if table.iter().filter(|f| f.label == e.label).count() > 1 {
            return Err(PhysicsError::field(
                "labels",
                format!("label {} listed twice", e.label),
            ));
        }
    }
    let needs_hu = table.iter().any(|e| e.density_g_cm3.is_none());
    if let Some(h) = hu {
        check_hu(h)?;
        if h.grid() != labels.grid() {
            return Err(PhysicsError::field(
                "labels",
                "the label volume's grid differs from the CT's",
            ));
        }
    } else if needs_hu {
        return Err(PhysicsError::field(
            "labels",
            "an entry takes its density from HU, and no CT was given",
        ));
    }
    let dims = labels.dims;
    let mut data = Vec::with_capacity(labels.data.len());
    for (i, &l) in labels.data.iter().enumerate() {
        let label = l.round() as i32;
        let entry = table
            .iter()
            .find(|e| e.label == label && l == label as f32)
            .ok_or_else(|| {
                let (x, y, z) = (i % dims[0], i / dims[0] % dims[1], i / (dims[0] * dims[1]));
                PhysicsError::field(
                    "labels",
                    format!("voxel ({x}, {y}, {z}) holds label {l}, not in the table"),
                )
            })?;
        let rho = match (entry.density_g_cm3, hu) {
            (Some(d), _) => d,
            (None, Some(h)) => density.density(h.data[i] as f64),
            (None, None) => unreachable!("checked above"),
        };
        let mut v = [0f32; 4];
        v[entry.material] = rho as f32;
        data.push(v);
    }
    Ok(MaterialVolume {
        grid: labels.grid(),
        channels,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn volume(units: Units, data: Vec<f32>) -> Volume {
        let n = data.len();
        Volume::new(
            [n, 1, 1],
            [1.0; 3],
            [0.0; 3],
            Volume::identity_direction(),
            units,
            data,
        )
        .unwrap()
    }

    #[test]
    fn density_models_match_their_sources() {
        let s = DensityModel::schneider();
        // DeepDRR: max(0, min(0.001029 HU + 1.030, 0.0005886 HU + 1.03)).
        for hu in [
            -2000.0, -1000.5, -1000.0, -850.0, -100.0, 0.0, 40.0, 1000.0, 3000.0,
        ] {
            let deepdrr = (0.001029 * hu + 1.030f64)
                .min(0.0005886 * hu + 1.03)
                .max(0.0);
            assert!((s.density(hu) - deepdrr).abs() < 1e-12, "{hu}");
        }
        let l = DensityModel::linear();
        assert_eq!(l.density(-1000.0), 0.0);
        assert_eq!(l.density(-1500.0), 0.0);
        assert_eq!(l.density(0.0), 1.0);
        assert!((l.density(1000.0) - 2.0).abs() < 1e-12);
        assert!(DensityModel::new(vec![(0.0, 1.0), (0.0, 2.0)]).is_err());
        assert!(DensityModel::new(vec![(0.0, 1.0)]).is_err());
    }

    #[test]
    fn thresholds_assign_upper_bounds_inclusive() {
        let hu = volume(
            Units::Hounsfield,
            vec![-1000.0, -800.0, -799.0, 0.0, 350.0, 351.0, 1500.0],
        );
        let d = DensityModel::schneider();
        let mv = from_thresholds(&hu, &DEEPDRR_THRESHOLDS_HU, &d).unwrap();
        assert_eq!(mv.channels, 3);
        let got: Vec<usize> = (0..7).map(|i| mv.voxel(i).unwrap().0).collect();
        assert_eq!(got, vec![0, 0, 1, 1, 1, 2, 2]);
        for (i, &h) in hu.data.iter().enumerate() {
            assert_eq!(mv.voxel(i).unwrap().1, d.density(h as f64) as f32);
        }
    }

    #[test]
    fn bad_segmentations_are_refused() {
        let hu = volume(Units::Hounsfield, vec![0.0]);
        let d = DensityModel::linear();
        let e = |r: Result<MaterialVolume, PhysicsError>| r.unwrap_err().to_string();
        assert_eq!(
            e(from_thresholds(&hu, &[1.0, 2.0, 3.0, 4.0], &d)),
            "`thresholds_hu`: 4 bounds make 5 materials; at most 4"
        );
        assert_eq!(
            e(from_thresholds(&hu, &[350.0, -800.0], &d)),
            "`thresholds_hu`: [350.0, -800.0] must be finite and ascending"
        );
        let mu = volume(Units::MuPerMm, vec![0.0]);
        assert_eq!(
            e(from_thresholds(&mu, &[0.0], &d)),
            "`volume`: MuPerMm voxels; materials come from Hounsfield units"
        );
        let labels = volume(Units::MuPerMm, vec![1.0, 7.0]);
        let hu2 = volume(Units::Hounsfield, vec![0.0, 0.0]);
        let entry = |label, material| LabelEntry {
            label,
            material,
            density_g_cm3: None,
        };
        assert_eq!(
            e(from_labels(&labels, Some(&hu2), &[entry(1, 0)], 2, &d)),
            "`labels`: voxel (1, 0, 0) holds label 7, not in the table"
        );
        assert_eq!(
            e(from_labels(&labels, Some(&hu2), &[entry(1, 2)], 2, &d)),
            "`labels`: label 1 names material 2 of 2"
        );
        assert_eq!(
            e(from_labels(
                &labels,
                None,
                &[entry(1, 0), entry(7, 1)],
                2,
                &d
            )),
            "`labels`: an entry takes its density from HU, and no CT was given"
        );
        assert_eq!(
            e(from_labels(
                &labels,
                Some(&hu),
                &[entry(1, 0), entry(7, 1)],
                2,
                &d
            )),
            "`labels`: the label volume's grid differs from the CT's"
        );
        assert_eq!(
            e(from_labels(
                &labels,
                Some(&hu2),
                &[entry(1, 0), entry(1, 1)],
                2,
                &d
            )),
            "`labels`: label 1 listed twice"
        );
    }

    /// A label volume made by thresholding the CT gives the same brick as the thresholds, bit
    /// for bit; labels with fixed densities give those densities.
    #[test]
    fn labels_equal_thresholds_where_they_coincide() {
        let hu_values: Vec<f32> = (0..400).map(|i| -1200.0 + 7.3 * i as f32).collect();
        let hu = volume(Units::Hounsfield, hu_values.clone());
        let d = DensityModel::schneider();
        let by_threshold = from_thresholds(&hu, &DEEPDRR_THRESHOLDS_HU, &d).unwrap();
        // Labels 10, 20, 30 as a segmentation tool might number them.
        let label_of = |h: f32| {
            if h <= -800.0 {
                10.0
            } else if h <= 350.0 {
                20.0
            } else {
                30.0
            }
        };
        let labels = volume(
            Units::MuPerMm,
            hu_values.iter().map(|&h| label_of(h)).collect(),
        );
        let table: Vec<LabelEntry> = [(10, 0), (20, 1), (30, 2)]
            .iter()
            .map(|&(label, material)| LabelEntry {
                label,
                material,
                density_g_cm3: None,
            })
            .collect();
        let by_label = from_labels(&labels, Some(&hu), &table, 3, &d).unwrap();
        assert_eq!(by_label, by_threshold);
        // Fixed densities need no CT.
        let fixed: Vec<LabelEntry> = table
            .iter()
            .map(|e| LabelEntry {
                density_g_cm3: Some(e.material as f64 + 0.5),
                ..*e
            })
            .collect();
        let mv = from_labels(&labels, None, &fixed, 3, &d).unwrap();
        for i in 0..hu_values.len() {
            let (m, rho) = mv.voxel(i).unwrap();
            assert_eq!(m, by_threshold.voxel(i).map_or(m, |v| v.0));
            assert_eq!(rho, m as f32 + 0.5);
        }
    }
}
