//! Materials from a label volume (a segmentation on the CT's grid): which material each label
//! is, and the CT coded so that the per-material `LabelMaterial` ops read each voxel's material
//! and density from one f32.
//!
//! The coding: material k of density ρ (g/cm³) is stored as ρ · 2^(40k - 60), so the stored
//! value's binary exponent names the material and multiplying back by 2^(60 - 40k) gives ρ bit
//! for bit (a power of two scales a float exactly). ρ from 2^-19 up to 2^19 g/cm³ keeps the four
//! bands apart; a voxel below 2^-19 g/cm³ (1.9e-6, a thousandth of air's density) is stored as
//! 0 and attenuates nothing. kernels/physics.cl `coded_density` decodes it on the device.

use std::collections::BTreeMap;

use super::error::PhysicsError;
use super::materials::{LabelEntry, MAX_MATERIALS, density_at};
use crate::volume::{Grid, Volume};

/// Fixed densities above this are refused (osmium, the densest element, is 22.6 g/cm³).
pub const MAX_LABEL_DENSITY_G_CM3: f64 = 1000.0;

/// Labels are compared as f32: integers up to 2^24 are exact.
pub const MAX_LABEL: i64 = 1 << 24;

/// Densities below this are coded as 0 (see the module doc).
pub const SMALLEST_CODED_G_CM3: f32 = 1.0 / (1 << 19) as f32;

/// The grids of a label volume and its CT coincide when every voxel centre lies within this
/// share of the CT's smallest spacing of the other's (checked at the grid's corners: both
/// grids are affine).
pub const GRID_TOLERANCE_VOXELS: f64 = 0.01;

/// What each label of a label volume is: the materials (built-in μ/ρ table names, in channel
/// order) and one entry per label.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelMaterials {
    pub materials: Vec<String>,
    pub entries: Vec<LabelEntry>,
}

impl LabelMaterials {
    /// `(label, material name, fixed density g/cm³ or None for "from HU")` per label; the
    /// materials in order of first appearance. Every name must be a built-in table.
    pub fn new(labels: &[(i64, String, Option<f64>)]) -> Result<LabelMaterials, PhysicsError> {
        let bad = |m: String| PhysicsError::field("label_materials", m);
        if labels.is_empty() {
            return Err(bad("no labels".into()));
        }
        let mut materials: Vec<String> = Vec::new();
        let mut entries: Vec<LabelEntry> = Vec::new();
        for (label, name, density) in labels {
            if label.abs() > MAX_LABEL {
                return Err(bad(format!(
                    "label {label}: labels range over ±{MAX_LABEL} (exact in f32)"
                )));
            }
            if entries.iter().any(|e| i64::from(e.label) == *label) {
                return Err(bad(format!("label {label} is listed twice")));
            }
            if let Some(d) = density
                && !(d.is_finite() && *d >= 0.0 && *d <= MAX_LABEL_DENSITY_G_CM3)
            {
                return Err(bad(format!(
                    "label {label}: density {d} g/cm³ must be from 0 to {MAX_LABEL_DENSITY_G_CM3}"
                )));
            }
            super::Material::builtin(name).map_err(|e| bad(format!("label {label}: {e}")))?;
            let material = match materials.iter().position(|m| m == name) {
                Some(k) => k,
                None => {
                    materials.push(name.clone());
                    materials.len() - 1
                }
            };
            if materials.len() > MAX_MATERIALS {
                return Err(bad(format!(
                    "{} materials ({}); at most {MAX_MATERIALS}",
                    materials.len(),
                    materials.join(", ")
                )));
            }
            entries.push(LabelEntry {
                label: *label as i32,
                material,
                density_g_cm3: *density,
            });
        }
        Ok(LabelMaterials { materials, entries })
    }

    /// `0=air,1=soft_tissue,2=bone_cortical,3=bone_cortical:1.92`: label=material, with an
    /// optional fixed density in g/cm³ after a colon (otherwise from the voxel's HU).
    pub fn parse(text: &str) -> Result<LabelMaterials, PhysicsError> {
        let bad = |m: String| PhysicsError::field("label_materials", m);
        let mut labels = Vec::new();
        for item in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (label, rest) = item
                .split_once('=')
                .ok_or_else(|| bad(format!("`{item}` is not LABEL=MATERIAL[:DENSITY]")))?;
            let label: i64 = label.trim().parse().map_err(|_| {
                bad(format!(
                    "`{item}`: `{}` is not an integer label",
                    label.trim()
                ))
            })?;
            let (name, density) = match rest.split_once(':') {
                None => (rest.trim(), None),
                Some((n, d)) => {
                    let d: f64 = d.trim().parse().map_err(|_| {
                        bad(format!(
                            "`{item}`: `{}` is not a density in g/cm³",
                            d.trim()
                        ))
                    })?;
                    (n.trim(), Some(d))
                }
            };
            labels.push((label, name.to_string(), density));
        }
        LabelMaterials::new(&labels)
    }

    fn entry(&self, label: f32) -> Option<&LabelEntry> {
        self.entries.iter().find(|e| e.label as f32 == label)
    }
}

/// `x` to 6 decimals, without trailing zeros (a header's f32 1.2 reads 1.2).
fn short(x: f64) -> String {
    let s = format!("{x:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.into() }
}

/// `dims 64x64x40, spacing 1 x 1 x 2.5 mm, origin (-32, -32, -50) mm, direction
/// [[1, 0, 0], [0, 1, 0], [0, 0, 1]]`.
pub fn describe_grid(g: &Grid) -> String {
    let d = g.dims;
    let s = g.spacing_mm.map(short);
    let o = g.origin_mm.map(short);
    let rows: Vec<String> = g
        .direction
        .iter()
        .map(|r| format!("[{}]", r.map(short).join(", ")))
        .collect();
    format!(
        "dims {}x{}x{}, spacing {} mm, origin ({}) mm, direction [{}]",
        d[0],
        d[1],
        d[2],
        s.join(" x "),
        o.join(", "),
        rows.join(", ")
    )
}

/// The label volume lies on the CT's grid: the same dims, and voxel centres within
/// [`GRID_TOLERANCE_VOXELS`] of the CT's smallest spacing.
pub fn check_grid(labels: &Grid, ct: &Grid) -> Result<(), PhysicsError> {
    let differ = |why: String| {
        PhysicsError::field(
            "label_volume",
            format!(
                "its grid ({}) is not the CT's ({}): {why}",
                describe_grid(labels),
                describe_grid(ct)
            ),
        )
    };
    if labels.dims != ct.dims {
        return Err(differ("the dims differ".into()));
    }
    let (a, b) = (labels.world_from_index(), ct.world_from_index());
    let mut worst = 0f64;
    for corner in 0..8 {
        let i = [0, 1, 2].map(|k| {
            if corner >> k & 1 == 1 {
                ct.dims[k].saturating_sub(1) as f64
            } else {
                0.0
            }
        });
        let (p, q) = (a.apply(i), b.apply(i));
        worst = worst.max((0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>().sqrt());
    }
    let tolerance = GRID_TOLERANCE_VOXELS * ct.min_spacing_mm();
    if worst.is_nan() || worst > tolerance {
        return Err(differ(format!(
            "voxel centres up to {worst:.3} mm apart, beyond {tolerance:.3} mm"
        )));
    }
    Ok(())
}

/// Every voxel of `labels` holds an integer listed in `map`; otherwise the unlisted labels are
/// named with how many voxels carry each (or the first voxel that holds no integer).
pub fn check_labels(labels: &Volume, map: &LabelMaterials) -> Result<(), PhysicsError> {
    let bad = |m: String| PhysicsError::field("label_volume", m);
    let dims = labels.dims;
    let mut unlisted: BTreeMap<i64, usize> = BTreeMap::new();
    for (i, &l) in labels.data.iter().enumerate() {
        if map.entry(l).is_some() {
            continue;
        }
        if l.fract() != 0.0 || l.abs() > MAX_LABEL as f32 {
            let (x, y, z) = (i % dims[0], i / dims[0] % dims[1], i / (dims[0] * dims[1]));
            return Err(bad(format!(
                "voxel ({x}, {y}, {z}) holds {l}, not an integer label up to ±{MAX_LABEL} \
                 (is it a label volume?)"
            )));
        }
        *unlisted.entry(l as i64).or_default() += 1;
    }
    if unlisted.is_empty() {
        return Ok(());
    }
    let listed: Vec<String> = map.entries.iter().map(|e| e.label.to_string()).collect();
    let named: Vec<String> = unlisted
        .iter()
        .take(8)
        .map(|(l, n)| format!("label {l} ({n} voxel{})", if *n == 1 { "" } else { "s" }))
        .collect();
    let more = unlisted.len().saturating_sub(8);
    Err(PhysicsError::field(
        "label_materials",
        format!(
            "{}{} in the label volume {} not listed (listed: {})",
            named.join(", "),
            if more > 0 {
                format!(" and {more} more labels")
            } else {
                String::new()
            },
            if unlisted.len() == 1 { "is" } else { "are" },
            listed.join(", ")
        ),
    ))
}

/// 2^e as an f32, for e in -126..=127 (exact: the bits of a power of two).
fn pow2(e: i32) -> f32 {
    f32::from_bits(((e + 127) as u32) << 23)
}

/// Material k of density ρ coded as one voxel (see the module doc).
pub fn code_voxel(material: usize, rho_g_cm3: f32) -> f32 {
    if rho_g_cm3 < SMALLEST_CODED_G_CM3 {
        return 0.0;
    }
    rho_g_cm3 * pow2(40 * material as i32 - 60)
}

/// The density of material `m` in a coded voxel, 0 where the voxel is another material
/// (kernels/physics.cl `coded_density`, the same integer steps).
pub fn coded_density(v: f32, m: i32) -> f32 {
    if v.is_nan() || v <= 0.0 {
        return 0.0;
    }
    let exponent = ((v.to_bits() >> 23) & 0xff) as i32 - 127;
    let k = (exponent + 80) / 40;
    if k == m { v * pow2(60 - 40 * m) } else { 0.0 }
}

/// The CT `hu` coded by `labels` (on its grid, every label listed in `map`): each voxel its
/// label's material, of the label's fixed density or, from its HU, the `points`' (the density
/// curve's [`super::DensityModel::kernel_points`], as the threshold ops use them). The result
/// keeps the CT's grid and units; only `LabelMaterial` ops read it.
pub fn code_labels(
    hu: &Volume,
    labels: &Volume,
    map: &LabelMaterials,
    points: &[[f32; 4]],
) -> Result<Volume, PhysicsError> {
    check_grid(&labels.grid(), &hu.grid())?;
    check_labels(labels, map)?;
    let data: Vec<f32> = hu
        .data
        .iter()
        .zip(labels.data.iter())
        .map(|(&h, &l)| {
            let e = map.entry(l).expect("check_labels found every label");
            let rho = match e.density_g_cm3 {
                Some(d) => d as f32,
                None => density_at(points, h),
            };
            // HU beyond 1.7e6 would pass 1000 g/cm³: kept within the coding's bands.
            code_voxel(e.material, rho.min(MAX_LABEL_DENSITY_G_CM3 as f32))
        })
        .collect();
    Ok(Volume {
        data: data.into(),
        ..hu.clone()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::materials::DensityModel;
    use crate::volume::Units;

    fn line(data: Vec<f32>, units: Units) -> Volume {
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

    /// Every density the coding keeps comes back bit for bit in its own channel and reads 0 in
    /// every other; the smallest is 2^-19 g/cm³.
    #[test]
    fn coded_voxels_decode_exactly() {
        let mut rho = SMALLEST_CODED_G_CM3;
        let mut samples = vec![0.0012f32, 1.0, 1.92, 1.0299, 22.59, 999.9];
        while rho < 1000.0 {
            samples.push(rho);
            samples.push(rho * 1.37);
            rho *= 3.1;
        }
        for m in 0..4 {
            for &r in &samples {
                let v = code_voxel(m, r);
                for k in 0..4 {
                    let want = if k == m as i32 { r } else { 0.0 };
                    assert_eq!(coded_density(v, k).to_bits(), want.to_bits(), "{m} {r} {k}");
                }
            }
            assert_eq!(code_voxel(m, SMALLEST_CODED_G_CM3 * 0.99), 0.0);
            assert_eq!(coded_density(0.0, m as i32), 0.0);
        }
    }

    #[test]
    fn mappings_parse_and_bad_ones_are_named() {
        let m = LabelMaterials::parse("0=air, 1=soft_tissue,2=bone_cortical,3=bone_cortical:1.92")
            .unwrap();
        assert_eq!(m.materials, ["air", "soft_tissue", "bone_cortical"]);
        assert_eq!(
            m.entries[3],
            LabelEntry {
                label: 3,
                material: 2,
                density_g_cm3: Some(1.92)
            }
        );
        let e = |s: &str| LabelMaterials::parse(s).unwrap_err().to_string();
        assert_eq!(
            e("0=air,0=water"),
            "`label_materials`: label 0 is listed twice"
        );
        assert_eq!(
            e("x=air"),
            "`label_materials`: `x=air`: `x` is not an integer label"
        );
        assert_eq!(
            e("1"),
            "`label_materials`: `1` is not LABEL=MATERIAL[:DENSITY]"
        );
        assert_eq!(
            e("1=water:-1"),
            "`label_materials`: label 1: density -1 g/cm³ must be from 0 to 1000"
        );
        assert!(e("1=wood").starts_with(
            "`label_materials`: label 1: `material`: no built-in material `wood`; known: "
        ));
        assert_eq!(
            e("1=air,2=water,3=soft_tissue,4=bone_cortical,5=iodine"),
            "`label_materials`: 5 materials (air, water, soft_tissue, bone_cortical, iodine); at most 4"
        );
    }

    #[test]
    fn unlisted_labels_are_counted_and_grids_compared() {
        let map = LabelMaterials::parse("0=air,1=water").unwrap();
        let labels = line(vec![0.0, 7.0, 1.0, 7.0, 9.0], Units::MuPerMm);
        assert_eq!(
            check_labels(&labels, &map).unwrap_err().to_string(),
            "`label_materials`: label 7 (2 voxels), label 9 (1 voxel) in the label volume are \
             not listed (listed: 0, 1)"
        );
        let half = line(vec![0.0, 0.5], Units::MuPerMm);
        assert_eq!(
            check_labels(&half, &map).unwrap_err().to_string(),
            "`label_volume`: voxel (1, 0, 0) holds 0.5, not an integer label up to ±16777216 \
             (is it a label volume?)"
        );
        let ct = line(vec![0.0; 5], Units::Hounsfield).grid();
        let mut g = labels.grid();
        assert!(check_grid(&g, &ct).is_ok());
        g.origin_mm[0] += 0.009; // within 1% of a 1 mm voxel
        assert!(check_grid(&g, &ct).is_ok());
        g.spacing_mm[0] = 1.01; // the far end 0.04 mm off
        assert_eq!(
            check_grid(&g, &ct).unwrap_err().to_string(),
            "`label_volume`: its grid (dims 5x1x1, spacing 1.01 x 1 x 1 mm, origin (0.009, 0, 0) \
             mm, direction [[1, 0, 0], [0, 1, 0], [0, 0, 1]]) is not the CT's (dims 5x1x1, \
             spacing 1 x 1 x 1 mm, origin (0, 0, 0) mm, direction [[1, 0, 0], [0, 1, 0], \
             [0, 0, 1]]): voxel centres up to 0.049 mm apart, beyond 0.010 mm"
        );
        let short = line(vec![0.0; 4], Units::MuPerMm).grid();
        assert!(
            check_grid(&short, &ct)
                .unwrap_err()
                .to_string()
                .ends_with(": the dims differ")
        );
    }

    /// Coding a CT by labels made from its own thresholds gives, per channel, the threshold
    /// ops' densities bit for bit; fixed densities replace the HU's.
    #[test]
    fn coded_labels_decode_to_the_threshold_densities() {
        let hu_values: Vec<f32> = (0..400).map(|i| -1200.0 + 7.3 * i as f32).collect();
        let hu = line(hu_values.clone(), Units::Hounsfield);
        let points = DensityModel::schneider().kernel_points();
        let bounds = crate::physics::materials::DEEPDRR_THRESHOLDS_HU;
        let label_of = |h: f32| 10.0 * (1 + bounds.iter().filter(|&&t| t < h).count()) as f32;
        let labels = line(
            hu_values.iter().map(|&h| label_of(h)).collect(),
            Units::MuPerMm,
        );
        let map = LabelMaterials::parse("10=air,20=soft_tissue,30=bone_cortical").unwrap();
        let coded = code_labels(&hu, &labels, &map, &points).unwrap();
        for (i, &h) in hu_values.iter().enumerate() {
            let want = crate::physics::materials::threshold_voxel(h, &bounds, &points);
            for (m, &rho) in want.iter().enumerate().take(3) {
                let w = if rho < SMALLEST_CODED_G_CM3 { 0.0 } else { rho };
                assert_eq!(
                    coded_density(coded.data[i], m as i32),
                    w,
                    "HU {h} material {m}"
                );
            }
        }
        let fixed = LabelMaterials::parse("10=air,20=soft_tissue,30=bone_cortical:1.92").unwrap();
        let coded = code_labels(&hu, &labels, &fixed, &points).unwrap();
        for (i, &h) in hu_values.iter().enumerate() {
            if label_of(h) == 30.0 {
                assert_eq!(coded_density(coded.data[i], 2), 1.92);
            }
        }
    }
}
