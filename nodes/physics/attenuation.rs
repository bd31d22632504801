//! Mass attenuation coefficients μ/ρ(E), cm²/g, tabulated with log-log interpolation.
//!
//! The shipped tables (data/mu_rho/*.csv) are Hubbell & Seltzer's elemental tables (NISTIR 5632,
//! the NIST "X-Ray Mass Attenuation Coefficients", coherent scattering included) as SpekPy 2.5.4
//! redistributes them, mixed by the mixture rule with NIST's Table 2 compositions
//! (data/generate.py). As in NIST's tables an absorption edge lists its energy twice, the value
//! below the edge first: at exactly the edge energy the value above applies.

use std::path::Path;

use super::error::{PhysicsError, read_text};
use super::table;

/// μ/ρ of one material over energy.
#[derive(Clone, Debug, PartialEq)]
pub struct MuTable {
    energies_kev: Vec<f64>,
    mu_rho_cm2_g: Vec<f64>,
}

impl MuTable {
    /// From CSV text (`energy_keV,mu_over_rho_cm2_per_g`): energies ascending, an edge repeated
    /// once, coefficients positive.
    pub fn parse(text: &str, origin: &str) -> Result<MuTable, PhysicsError> {
        let rows = table::parse(text, origin, ["energy_keV", "mu_over_rho_cm2_per_g"])?;
        if rows.len() < 2 {
            return Err(PhysicsError::table(
                origin,
                rows[0].line,
                "one row; interpolation needs two",
            ));
        }
        for (k, r) in rows.iter().enumerate() {
            if r.x <= 0.0 || r.y <= 0.0 {
                return Err(PhysicsError::table(
                    origin,
                    r.line,
                    format!("energy {} keV and μ/ρ {} must be positive", r.x, r.y),
                ));
            }
            if k > 0 && r.x < rows[k - 1].x {
                return Err(PhysicsError::table(
                    origin,
                    r.line,
                    format!(
                        "energy {} keV below the row before ({} keV)",
                        r.x,
                        rows[k - 1].x
                    ),
                ));
            }
            if k > 1 && r.x == rows[k - 1].x && r.x == rows[k - 2].x {
                return Err(PhysicsError::table(
                    origin,
                    r.line,
                    format!("energy {} keV a third time (an edge lists it twice)", r.x),
                ));
            }
        }
        if rows[0].x == rows[1].x || rows[rows.len() - 1].x == rows[rows.len() - 2].x {
            return Err(PhysicsError::table(
                origin,
                rows[0].line,
                "an edge at the end of the table has no segment beyond it",
            ));
        }
        Ok(MuTable {
            energies_kev: rows.iter().map(|r| r.x).collect(),
            mu_rho_cm2_g: rows.iter().map(|r| r.y).collect(),
        })
    }

    pub fn load(path: &Path) -> Result<MuTable, PhysicsError> {
        MuTable::parse(&read_text(path)?, &path.display().to_string())
    }

    /// A coefficient independent of energy (tests, and the monochromatic limit of a calibrated
    /// `HuToMu`).
    pub fn constant(mu_rho_cm2_g: f64) -> MuTable {
        MuTable {
            energies_kev: vec![1.0, 1000.0],
            mu_rho_cm2_g: vec![mu_rho_cm2_g; 2],
        }
    }

    /// The energies the table covers, keV.
    pub fn range_kev(&self) -> (f64, f64) {
        (
            self.energies_kev[0],
            self.energies_kev[self.energies_kev.len() - 1],
        )
    }

    /// μ/ρ at `e_kev`, cm²/g: log-log between the tabulated energies, the value above an edge at
    /// the edge itself; `None` outside the table.
    pub fn at(&self, e_kev: f64) -> Option<f64> {
        let (lo, hi) = self.range_kev();
        if !(e_kev >= lo && e_kev <= hi) {
            return None;
        }
        let e = &self.energies_kev;
        let m = &self.mu_rho_cm2_g;
        // The last row at or below e: at an edge's energy that is the upper of its two rows.
        let i = e.partition_point(|&x| x <= e_kev) - 1;
        if i + 1 == e.len() {
            return Some(m[i]);
        }
        let f = (e_kev / e[i]).ln() / (e[i + 1] / e[i]).ln();
        Some((m[i].ln() + f * (m[i + 1] / m[i]).ln()).exp())
    }

    /// As `at`, or an error naming `material` where the energy is outside the table.
    pub fn at_checked(&self, e_kev: f64, material: &str) -> Result<f64, PhysicsError> {
        self.at(e_kev).ok_or_else(|| {
            let (lo, hi) = self.range_kev();
            PhysicsError::field(
                "energy_kev",
                format!("{e_kev} keV is outside the table of {material} ({lo} to {hi} keV)"),
            )
        })
    }
}

/// A material: its μ/ρ table and nominal density (for fixed-density labels and slabs; voxel
/// densities come from a density model).
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub name: String,
    pub mu_rho: MuTable,
    pub nominal_density_g_cm3: f64,
}

/// The shipped materials: name, nominal density (NIST's, g/cm³), table.
const BUILTIN: &[(&str, f64, &str)] = &[
    ("air", 1.20479e-3, include_str!("data/mu_rho/air.csv")),
    ("water", 1.0, include_str!("data/mu_rho/water.csv")),
    (
        "soft_tissue",
        1.06,
        include_str!("data/mu_rho/soft_tissue.csv"),
    ),
    (
        "bone_cortical",
        1.92,
        include_str!("data/mu_rho/bone_cortical.csv"),
    ),
    (
        "aluminium",
        2.699,
        include_str!("data/mu_rho/aluminium.csv"),
    ),
    ("iodine", 4.93, include_str!("data/mu_rho/iodine.csv")),
    ("csi", 4.51, include_str!("data/mu_rho/csi.csv")),
];

/// The names `Material::builtin` knows.
pub fn builtin_names() -> Vec<&'static str> {
    BUILTIN.iter().map(|b| b.0).collect()
}

impl Material {
    /// A shipped material by name (`water`, `bone_cortical`, ...; see `builtin_names`).
    pub fn builtin(name: &str) -> Result<Material, PhysicsError> {
        let (n, density, text) = BUILTIN.iter().find(|b| b.0 == name).ok_or_else(|| {
            PhysicsError::field(
                "material",
                format!(
                    "no built-in material `{name}`; known: {}",
                    builtin_names().join(", ")
                ),
            )
        })?;
        Ok(Material {
            name: n.to_string(),
            mu_rho: MuTable::parse(text, &format!("builtin:mu_rho/{n}.csv"))?,
            nominal_density_g_cm3: *density,
        })
    }
}

/// μ_en/ρ of dry air (NISTIR 5632 Table 4), for air kerma: the half-value layer check.
pub fn air_mu_en() -> MuTable {
    let text = include_str!("data/mu_en_rho/air.csv")
        .replace("mu_en_over_rho_cm2_per_g", "mu_over_rho_cm2_per_g");
    MuTable::parse(&text, "builtin:mu_en_rho/air.csv").expect("the shipped table parses")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn builtin(name: &str) -> MuTable {
        Material::builtin(name).unwrap().mu_rho
    }

    #[test]
    fn every_builtin_table_parses() {
        for name in builtin_names() {
            let m = Material::builtin(name).unwrap();
            assert_eq!(m.mu_rho.range_kev(), (1.0, 1000.0), "{name}");
        }
        air_mu_en();
        assert_eq!(
            Material::builtin("bone").unwrap_err().to_string(),
            "`material`: no built-in material `bone`; known: air, water, soft_tissue, \
             bone_cortical, aluminium, iodine, csi"
        );
    }

    /// NIST's own compound and element tables (NISTIR 5632 Table 3 and 4) at tabulated energies,
    /// four figures: the mixture of the elemental tables reproduces them to 0.1 %.
    #[test]
    fn matches_nist_at_tabulated_energies() {
        let spots: &[(&str, f64, f64)] = &[
            ("water", 20.0, 0.8096),
            ("water", 40.0, 0.2683),
            ("water", 60.0, 0.2059),
            ("water", 80.0, 0.1837),
            ("water", 100.0, 0.1707),
            ("water", 150.0, 0.1505),
            ("aluminium", 20.0, 3.441),
            ("aluminium", 60.0, 0.2778),
            ("aluminium", 100.0, 0.1704),
            ("bone_cortical", 60.0, 0.3148),
            ("bone_cortical", 100.0, 0.1855),
            ("iodine", 50.0, 12.32),
            ("iodine", 100.0, 1.942),
        ];
        for &(name, e, nist) in spots {
            let v = builtin(name).at(e).unwrap();
            assert!(
                (v / nist - 1.0).abs() < 1e-3,
                "{name} {e} keV: {v}, NIST {nist}"
            );
        }
    }

    /// The iodine K edge (33.17 keV in the table): below it the lower branch, at and above it
    /// the upper, each continuous on its own side; a ratio of about 5.5 across.
    #[test]
    fn edges_take_the_side_of_the_energy() {
        let i = builtin("iodine");
        let edge = 33.17;
        assert_eq!(i.at(edge), Some(35.83));
        let below = i.at(edge - 1e-9).unwrap();
        assert!((below - 6.553).abs() < 1e-6, "{below}");
        let above = i.at(edge + 1e-9).unwrap();
        assert!((above - 35.83).abs() < 1e-5, "{above}");
        // Just below the edge the value comes from the segment ending there, not beyond it.
        let (e0, m0) = (30.0, i.at(30.0).unwrap());
        let mid = (e0 * edge).sqrt();
        let expected = (m0 * 6.553f64).sqrt();
        assert!((i.at(mid).unwrap() / expected - 1.0).abs() < 1e-12);
    }

    /// Log-log interpolation is exact for a power law between rows, and the table's end
    /// energies are inside it, beyond them nothing.
    #[test]
    fn log_log_is_exact_for_power_laws() {
        let text = "energy_keV,mu_over_rho_cm2_per_g\n10,8\n20,1\n40,0.125\n";
        let t = MuTable::parse(text, "p.csv").unwrap();
        for e in [10.0, 13.0, 20.0, 27.5, 40.0] {
            let expected = 8.0 * (e / 10.0f64).powi(-3);
            assert!((t.at(e).unwrap() / expected - 1.0).abs() < 1e-12, "{e}");
        }
        assert_eq!(t.at(9.999), None);
        assert_eq!(t.at(40.001), None);
        assert_eq!(
            t.at_checked(50.0, "p").unwrap_err().to_string(),
            "`energy_kev`: 50 keV is outside the table of p (10 to 40 keV)"
        );
    }

    #[test]
    fn bad_tables_name_the_line() {
        let err = |t: &str| MuTable::parse(t, "m.csv").unwrap_err().to_string();
        assert_eq!(
            err("10,1\n20,-1\n"),
            "m.csv:2: energy 20 keV and μ/ρ -1 must be positive"
        );
        assert_eq!(
            err("10,1\n30,1\n20,1\n"),
            "m.csv:3: energy 20 keV below the row before (30 keV)"
        );
        assert_eq!(
            err("10,1\n20,1\n20,2\n20,3\n30,1\n"),
            "m.csv:4: energy 20 keV a third time (an edge lists it twice)"
        );
        assert_eq!(err("10,1\n"), "m.csv:1: one row; interpolation needs two");
        let missing = MuTable::load(Path::new("/nonexistent/x.csv")).unwrap_err();
        assert!(
            missing.to_string().starts_with("/nonexistent/x.csv: "),
            "{missing}"
        );
    }
}
