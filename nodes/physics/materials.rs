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

    /// The points as the kernel takes them, in f32: (HU, g/cm³, slope to the next point, 0);
    /// the last point's slope repeats the one before (it extends that segment).
    pub fn kernel_points(&self) -> Vec<[f32; 4]> {
        let p = &self.points;
        let slope = |k: usize| ((p[k + 1].1 - p[k].1) / (p[k + 1].0 - p[k].0)) as f32;
        (0..p.len())
            .map(|k| {
                let s = slope(k.min(p.len() - 2));
                [p[k].0 as f32, p[k].1 as f32, s, 0.0]
            })
            .collect()
    }
}

/// g/cm³ at `hu` from [`DensityModel::kernel_points`], in the kernel's f32 steps
/// (kernels/physics.cl `density_at`).
pub fn density_at(points: &[[f32; 4]], hu: f32) -> f32 {
    let mut k = 1;
    while k < points.len() - 1 && points[k][0] <= hu {
        k += 1;
    }
    let a = points[k - 1];
    (a[1] + (hu - a[0]) * a[2]).max(0.0)
}

/// One voxel by thresholds: material k for HU <= `upper_hu[k]` (ascending), the last above
/// every bound; its density in that channel (kernels/physics.cl `materials_thresholds`).
pub fn threshold_voxel(hu: f32, upper_hu: &[f32], points: &[[f32; 4]]) -> [f32; 4] {
    let mut m = 0;
    for &t in upper_hu {
        m += usize::from(t < hu);
    }
    let mut v = [0f32; 4];
    v[m] = density_at(points, hu);
    v
}

/// A label table as the kernel takes it: (label, material, density g/cm³ or NaN for "from
/// HU", 0) per entry.
pub fn kernel_labels(table: &[LabelEntry]) -> Vec<[f32; 4]> {
    table
        .iter()
        .map(|e| {
            [
                e.label as f32,
                e.material as f32,
                e.density_g_cm3.map_or(f32::NAN, |d| d as f32),
                0.0,
            ]
        })
        .collect()
}

/// One voxel by label (kernels/physics.cl `materials_labels`): the first entry whose label
/// equals the voxel's value, its material holding the entry's density or the HU's; `None`
/// where no entry matches.
pub fn label_voxel(
    label: f32,
    hu: f32,
    entries: &[[f32; 4]],
    points: &[[f32; 4]],
) -> Option<[f32; 4]> {
    let e = entries.iter().find(|e| e[0] == label)?;
    let rho = if e[2].is_nan() {
        density_at(points, hu)
    } else {
        e[2]
    };
    let mut v = [0f32; 4];
    v[e[1] as usize] = rho;
    Some(v)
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
    let points = density.kernel_points();
    let data = hu
        .data
        .iter()
        .map(|&h| threshold_voxel(h, upper_hu, &points))
        .collect();
    Ok(MaterialVolume {
        grid: hu.grid(),
        channels,
        data,
    })
}

/// Every voxel of `labels` holds a label of the table (an integer value, equal as a float to
/// an entry's label), or the first that does not is named.
pub fn check_labels_listed(labels: &Volume, table: &[LabelEntry]) -> Result<(), PhysicsError> {
    let dims = labels.dims;
    let known: Vec<f32> = table.iter().map(|e| e.label as f32).collect();
    for (i, &l) in labels.data.iter().enumerate() {
        if !known.contains(&l) {
            let (x, y, z) = (i % dims[0], i / dims[0] % dims[1], i / (dims[0] * dims[1]));
            return Err(PhysicsError::field(
                "labels",
                format!("voxel ({x}, {y}, {z}) holds label {l}, not in the table"),
            ));
        }
    }
    Ok(())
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
    check_labels_listed(labels, table)?;
    let (entries, points) = (kernel_labels(table), density.kernel_points());
    let data = labels
        .data
        .iter()
        .enumerate()
        .map(|(i, &l)| {
            let h = hu.map_or(0.0, |h| h.data[i]);
            label_voxel(l, h, &entries, &points).expect("every label was found in the table")
        })
        .collect();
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
            // The kernel's f32 steps, within a few ulp of the f64 model.
            let rho = mv.voxel(i).unwrap().1;
            assert_eq!(rho, density_at(&d.kernel_points(), h));
            assert!(
                (rho as f64 - d.density(h as f64)).abs() < 1e-6,
                "{h}: {rho}"
            );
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
