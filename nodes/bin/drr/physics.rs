//! The physics flags of `render` (issue 22): a spectrum and materials, scatter, noise. None of
//! them: the graph is rendered as it is, with no physics node in its plan.

use std::path::PathBuf;

use clap::Args;
use drr::physics::{
    LabelMaterials, NoiseOptions, PhysicsOptions, ScatterOptions, ScatterWidth, SpectralOptions,
};
use drr::vocab::{DensityCurve, DetectorResponse, ScatterFrom};

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum DensityArg {
    /// DeepDRR's fit to Schneider et al. (1996).
    Schneider,
    /// 1 + HU/1000 g/cm³.
    Linear,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum DetectorArg {
    /// Each photon weighted by its energy (flat panels).
    Integrating,
    /// Each photon counts 1.
    Counting,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum ScatterSourceArg {
    /// The scatter follows the primary (a uniform scatter-to-primary ratio).
    Primary,
    /// p ln(1/p): scatter grows with the attenuation along the ray, none in the open field.
    Single,
}

/// Materials and the HU bounds between them: `air,soft_tissue,bone_cortical:-800,350`.
#[derive(Clone, Debug)]
pub struct MaterialsArg {
    pub names: Vec<String>,
    pub upper_hu: Vec<f32>,
}

fn parse_materials(s: &str) -> Result<MaterialsArg, String> {
    let (names, bounds) = s.split_once(':').unwrap_or((s, ""));
    let names: Vec<String> = names
        .split(',')
        .map(|n| n.trim().to_string())
        .filter(|n| !n.is_empty())
        .collect();
    if names.is_empty() || names.len() > 4 {
        return Err(format!("`{s}`: 1 to 4 materials, comma-separated"));
    }
    for n in &names {
        drr::physics::Material::builtin(n).map_err(|e| e.to_string())?;
    }
    let upper_hu: Vec<f32> = if bounds.trim().is_empty() {
        match names.len() {
            3 => drr::physics::materials::DEEPDRR_THRESHOLDS_HU.to_vec(),
            1 => vec![],
            k => {
                return Err(format!(
                    "`{s}`: {k} materials need {} HU bounds after a colon, e.g. `:-800,350`",
                    k - 1
                ));
            }
        }
    } else {
        bounds
            .split(',')
            .map(|b| {
                b.trim()
                    .parse::<f32>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| format!("`{b}` is not a HU bound"))
            })
            .collect::<Result<_, _>>()?
    };
    if upper_hu.len() + 1 != names.len() {
        return Err(format!(
            "`{s}`: {} materials need {} HU bounds, not {}",
            names.len(),
            names.len() - 1,
            upper_hu.len()
        ));
    }
    if upper_hu.windows(2).any(|w| w[1] <= w[0]) {
        return Err(format!("`{s}`: the HU bounds must ascend"));
    }
    Ok(MaterialsArg { names, upper_hu })
}

/// A spectrum that loads: a built-in name or a readable, valid CSV file.
fn parse_spectrum(s: &str) -> Result<String, String> {
    drr::physics::Spectrum::named_or_file(s)
        .map(|_| s.to_string())
        .map_err(|e| e.to_string())
}

fn parse_bins(s: &str) -> Result<u32, String> {
    match s.trim().parse::<u32>() {
        Ok(v) if (1..=1024).contains(&v) => Ok(v),
        _ => Err(format!("`{s}` is not a number of bins from 1 to 1024")),
    }
}

fn parse_number(s: &str, low: f64, high: f64, what: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v >= low && v <= high => Ok(v),
        _ => Err(format!("`{s}` is not {what}")),
    }
}

fn parse_photons(s: &str) -> Result<f64, String> {
    parse_number(
        s,
        f64::MIN_POSITIVE,
        drr::physics::noise::MAX_PHOTONS,
        "a photon count from above 0 to 1e15",
    )
}

fn parse_sigma(s: &str) -> Result<f64, String> {
    parse_number(s, 0.0, 1e15, "a standard deviation of 0 or more photons")
}

fn parse_spr(s: &str) -> Result<f32, String> {
    parse_number(s, 0.0, 1e3, "a scatter-to-primary ratio from 0 to 1000").map(|v| v as f32)
}

fn parse_sigma_px(s: &str) -> Result<f32, String> {
    parse_number(s, 1e-3, 200.0, "a kernel width from above 0 to 200 pixels").map(|v| v as f32)
}

fn parse_sigma_mm(s: &str) -> Result<f32, String> {
    parse_number(s, 1e-3, 1e4, "a kernel width from above 0 to 10000 mm").map(|v| v as f32)
}

fn parse_label_materials(s: &str) -> Result<LabelMaterials, String> {
    LabelMaterials::parse(s).map_err(|e| match e {
        drr::physics::PhysicsError::Field { message, .. } => message,
        e => e.to_string(),
    })
}

/// X-ray physics on request (README: Physics). Without these flags the render is the
/// monochromatic line integral.
#[derive(Args, Clone, Debug, Default)]
pub struct XrayArgs {
    /// Polychromatic: a built-in tungsten spectrum (60kVp, 80kVp, 100kVp, 120kVp) or a CSV
    /// file of `energy_kev,photons`; the volume's HU become materials (--materials).
    #[arg(long, value_name = "NAME|FILE", value_parser = parse_spectrum)]
    pub spectrum: Option<String>,
    /// Energy bins the spectrum is reduced to [default: 64].
    #[arg(long, value_parser = parse_bins, requires = "spectrum", allow_hyphen_values = true)]
    pub bins: Option<u32>,
    /// Materials (built-in μ/ρ tables: air, water, soft_tissue, bone_cortical, aluminium,
    /// iodine, csi) and the HU bounds between them
    /// [default: air,soft_tissue,bone_cortical:-800,350].
    #[arg(long, value_name = "NAMES[:HU,...]", value_parser = parse_materials, requires = "spectrum", allow_hyphen_values = true)]
    pub materials: Option<MaterialsArg>,
    /// Materials from a label volume on the CT's grid (integer voxels, any format `-I` reads)
    /// instead of HU bounds; each label's material from --label-materials.
    #[arg(long, value_name = "PATH", requires_all = ["spectrum", "label_materials"])]
    pub label_volume: Option<PathBuf>,
    /// What each label is: `0=air,1=soft_tissue,2=bone_cortical,3=bone_cortical:1.92` (a
    /// density in g/cm³ after a colon, otherwise from the voxel's HU by --density). Every label
    /// in the volume must be listed.
    #[arg(long, value_name = "LABEL=MATERIAL[:G_CM3],...", value_parser = parse_label_materials, requires = "label_volume", conflicts_with = "materials", allow_hyphen_values = true)]
    pub label_materials: Option<LabelMaterials>,
    /// Density from HU [default: schneider].
    #[arg(long, value_enum, requires = "spectrum")]
    pub density: Option<DensityArg>,
    /// Detector response [default: integrating].
    #[arg(long, value_enum, requires = "spectrum")]
    pub detector: Option<DetectorArg>,
    /// Scatter: a kernel estimate at this scatter-to-primary ratio, added before noise.
    #[arg(long, value_name = "SPR", value_parser = parse_spr, allow_hyphen_values = true)]
    pub scatter: Option<f32>,
    /// Width (sigma) of the scatter kernel, detector pixels [default: 30].
    #[arg(long, value_name = "PX", value_parser = parse_sigma_px, requires = "scatter", allow_hyphen_values = true)]
    pub scatter_sigma: Option<f32>,
    /// Width (sigma) of the scatter kernel in mm at the detector plane (converted with the
    /// pixel pitch, --detector-size / --dim), instead of --scatter-sigma.
    #[arg(long, value_name = "MM", value_parser = parse_sigma_mm, requires = "scatter", conflicts_with = "scatter_sigma", allow_hyphen_values = true)]
    pub scatter_sigma_mm: Option<f32>,
    /// What the scatter kernel spreads [default: single].
    #[arg(long, value_enum, requires = "scatter")]
    pub scatter_source: Option<ScatterSourceArg>,
    /// Poisson noise: photons per pixel in the open field.
    #[arg(long, value_name = "N", value_parser = parse_photons, allow_hyphen_values = true)]
    pub photons: Option<f64>,
    /// Gaussian electronic noise, standard deviation in photons [default: 0].
    #[arg(long, value_name = "SIGMA", value_parser = parse_sigma, requires = "photons", allow_hyphen_values = true)]
    pub electronic_sigma: Option<f64>,
    /// Seed of the noise: the same seed gives the same image on any devices [default: 0].
    #[arg(long, requires = "photons")]
    pub seed: Option<u64>,
}

impl XrayArgs {
    /// No physics asked for: the graph renders as it is.
    pub fn is_empty(&self) -> bool {
        self.spectrum.is_none() && self.scatter.is_none() && self.photons.is_none()
    }

    /// The options, a scatter width in mm converted with `pixel_pitch_mm` (rows, columns); the
    /// materials from HU bounds (`job_graph_with` sets a label volume's).
    pub fn options(&self, pixel_pitch_mm: [f64; 2]) -> PhysicsOptions {
        PhysicsOptions {
            spectral: self.spectrum.as_ref().map(|s| {
                let mut o = SpectralOptions::deepdrr(s, self.bins.unwrap_or(64));
                if let Some(m) = &self.materials {
                    o.materials = m.names.clone();
                    o.upper_hu = m.upper_hu.clone();
                }

                o.density = match self.density {
                    Some(DensityArg::Linear) => DensityCurve::Linear,
                    _ => DensityCurve::Schneider,
                };
                o.detector = match self.detector {
                    Some(DetectorArg::Counting) => DetectorResponse::PhotonCounting,
                    _ => DetectorResponse::EnergyIntegrating,
                };
                o
            }),
            scatter: self.scatter.map(|spr| ScatterOptions {
                spr,
                width: match self.scatter_sigma_mm {
                    Some(sigma_mm) => ScatterWidth::DetectorMm {
                        sigma_mm,
                        pixel_pitch_mm,
                    },
                    None => ScatterWidth::Pixels(self.scatter_sigma.unwrap_or(30.0)),
                },
                source: match self.scatter_source {
                    Some(ScatterSourceArg::Primary) => ScatterFrom::Primary,
                    _ => ScatterFrom::SingleScatter,
                },
            }),
            noise: self.photons.map(|photons_per_pixel| NoiseOptions {
                photons_per_pixel,
                electronic_sigma: self.electronic_sigma.unwrap_or(0.0),
                seed: self.seed.unwrap_or(0),
            }),
        }
    }
}
