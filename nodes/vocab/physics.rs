//! The physics vocabulary (issue 22): the option types of the `Material`, `Scatter` and `Noise`
//! filter ops, and `Polychromatic`, the node that turns M per-material line integrals (one
//! image per material, each from its own march) into -ln(I/I0) or I/I0 through a spectrum.

use drr_engine::{
    Arg, Describe, DescribeCtx, HostBytes, MemDesc, Node, NodeError, ParamProblem,
    PlacementRequest, Port, PortKind, RecordCtx, Stage, port,
};
use serde::{Deserialize, Serialize};

use super::{Drr, ImageKind, Meta, On, linear_global, problem};
use crate::kernels::physics as phys;
use crate::physics::materials::{DensityModel, MAX_MATERIALS};
use crate::physics::{BinTable, Bins, Detector, DetectorKind, Material, Noise, Spectrum};

/// How HU become g/cm³ in a `Material` op.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum DensityCurve {
    /// DeepDRR's two-line fit to Schneider et al. (1996).
    #[default]
    Schneider,
    /// ρ = 1 + HU/1000 g/cm³ (the definition of HU).
    Linear,
}

impl DensityCurve {
    pub fn model(self) -> DensityModel {
        match self {
            DensityCurve::Schneider => DensityModel::schneider(),
            DensityCurve::Linear => DensityModel::linear(),
        }
    }
}

/// What a `Scatter` op spreads: the primary, or the single-scatter amplitude p ln(1/p).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum ScatterFrom {
    Primary,
    #[default]
    SingleScatter,
}

pub(crate) fn check_density(index: u32, upper_hu: &[f32], out: &mut Vec<ParamProblem>) {
    if upper_hu.len() >= MAX_MATERIALS {
        out.push(problem(
            "upper_hu",
            format!(
                "{} bounds make {} materials; at most {MAX_MATERIALS}",
                upper_hu.len(),
                upper_hu.len() + 1
            ),
        ));
    }
    if upper_hu.iter().any(|t| !t.is_finite()) || upper_hu.windows(2).any(|w| w[1] <= w[0]) {
        out.push(problem(
            "upper_hu",
            format!("{upper_hu:?} must be finite and ascending"),
        ));
    }
    if index as usize > upper_hu.len() {
        out.push(problem(
            "index",
            format!(
                "{index}: {} bounds make materials 0 to {}",
                upper_hu.len(),
                upper_hu.len()
            ),
        ));
    }
}

pub(crate) fn check_noise(photons: f64, sigma: f64, seed: u64, out: &mut Vec<ParamProblem>) {
    let n = Noise {
        photons_per_pixel: photons,
        electronic_sigma_photons: sigma,
        seed,
    };
    if let Err(crate::physics::PhysicsError::Field { field, message }) = n.check() {
        let field = if field == "electronic_sigma_photons" {
            "electronic_sigma"
        } else {
            field
        };
        out.push(problem(field, message));
    }
}

/// The `material_density` arguments after (v, n): shape (index, bounds, points), the bounds,
/// and the density points' HU, g/cm³ and slopes.
pub(crate) fn material_args(index: u32, upper_hu: &[f32], density: DensityCurve) -> Vec<Arg> {
    let points = density.model().kernel_points();
    let mut upper = [0f32; 4];
    for (u, t) in upper.iter_mut().zip(upper_hu) {
        *u = *t;
    }
    let col = |c: usize| {
        let mut v = [0f32; 4];
        for (x, p) in v.iter_mut().zip(&points) {
            *x = p[c];
        }
        v
    };
    vec![
        Arg::I32x4([
            index as i32,
            upper_hu.len().min(4) as i32,
            points.len().min(4) as i32,
            0,
        ]),
        Arg::F32x4(upper),
        Arg::F32x4(col(0)),
        Arg::F32x4(col(1)),
        Arg::F32x4(col(2)),
    ]
}

/// How the detector weighs photons.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum DetectorResponse {
    /// Each photon weighted by its energy (flat panels).
    #[default]
    EnergyIntegrating,
    /// Each photon counts 1.
    PhotonCounting,
}

/// What `Polychromatic` writes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum PolyOutput {
    /// -ln(I/I0), a drop-in for the monochromatic line integral.
    #[default]
    LineIntegral,
    /// I/I0, for scatter and noise.
    Intensity,
}

fn default_bins() -> u32 {
    64
}

fn default_on() -> On {
    On::Auto
}

/// Per pixel I/I0 = Σ_b w_b exp(-Σ_m c_bm L_m): input `m<k>` is material k's line integral of
/// density (g/cm³·mm), `materials[k]` its μ/ρ table, the spectrum reduced to `bins` bins.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Polychromatic {
    /// A built-in spectrum (`60kVp`, `80kVp`, `100kVp`, `120kVp`) or a CSV file.
    pub spectrum: String,
    /// Built-in μ/ρ tables, one per input, in input order (at most 4).
    pub materials: Vec<String>,
    #[serde(default = "default_bins")]
    pub bins: u32,
    #[serde(default)]
    pub detector: DetectorResponse,
    #[serde(default)]
    pub output: PolyOutput,
    #[serde(default = "default_on")]
    pub on: On,
    /// One input, `channels`, holding every material's plane (a `RayMarch` with `materials`,
    /// one pass); false: one input per material, `m0` to `m3`.
    #[serde(default, skip_serializing_if = "is_false")]
    pub packed: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// Most bins accepted: beyond it the per-pixel loop costs more than a march.
const MAX_BINS: u32 = 1024;

const MATERIAL_INPUTS: &[Port] = &[
    port("m0", PortKind::Image),
    port("m1", PortKind::Image),
    port("m2", PortKind::Image),
    port("m3", PortKind::Image),
];
const PACKED_INPUT: &[Port] = &[port("channels", PortKind::Image)];
const POLY_OUT: &[Port] = &[port("image", PortKind::Image)];

impl Polychromatic {
    /// The spectrum in bins as the kernel takes them.
    pub fn table(&self) -> Result<BinTable, crate::physics::PhysicsError> {
        let spectrum = Spectrum::named_or_file(&self.spectrum)?;
        let materials = self
            .materials
            .iter()
            .map(|m| Material::builtin(m))
            .collect::<Result<Vec<_>, _>>()?;
        let mus: Vec<_> = materials.iter().map(|m| &m.mu_rho).collect();
        let kind = match self.detector {
            DetectorResponse::EnergyIntegrating => DetectorKind::EnergyIntegrating,
            DetectorResponse::PhotonCounting => DetectorKind::PhotonCounting,
        };
        let bins = Bins::new(&spectrum, &Detector::ideal(kind), &mus, self.bins as usize)?;
        Ok(bins.to_f32())
    }

    fn channels(&self) -> usize {
        self.materials.len().clamp(1, MAX_MATERIALS)
    }

    fn table_or_err(&self) -> Result<BinTable, NodeError> {
        self.table().map_err(|e| NodeError::new(e.to_string()))
    }
}

impl Node for Polychromatic {
    type V = Drr;

    fn kind(&self) -> &'static str {
        "Polychromatic"
    }
    fn inputs(&self) -> &'static [Port] {
        if self.packed {
            PACKED_INPUT
        } else {
            &MATERIAL_INPUTS[..self.channels()]
        }
    }
    fn outputs(&self) -> &'static [Port] {
        POLY_OUT
    }
    fn check(&self) -> Vec<ParamProblem> {
        let mut out = Vec::new();
        if self.materials.is_empty() || self.materials.len() > MAX_MATERIALS {
            out.push(problem(
                "materials",
                format!("{} materials; 1 to {MAX_MATERIALS}", self.materials.len()),
            ));
        }
        if self.bins == 0 || self.bins > MAX_BINS {
            out.push(problem(
                "bins",
                format!("{} must be between 1 and {MAX_BINS}", self.bins),
            ));
        }
        if out.is_empty() {
            if let Err(e) = self.table() {
                let field = match &e {
                    crate::physics::PhysicsError::Field { field, .. } if *field == "material" => {
                        "materials"
                    }
                    crate::physics::PhysicsError::Field { field, .. } => field,
                    _ => "spectrum",
                };
                out.push(problem(field, e.to_string()));
            }
        }
        out
    }
    fn placement(&self) -> PlacementRequest {
        self.on.request()
    }
    fn describe(&self, ctx: &DescribeCtx<'_, Drr>) -> Result<Describe<Drr>, NodeError> {
        let mut image = ctx.input(0)?;
        let [rows, cols] = ctx.subject.detector;
        let plane = rows * cols * ctx.subject.batch.max(1);
        let planes =
            super::march_materials::planes_of(image.bytes(), plane, "Polychromatic's input")
                .map_err(NodeError::new)?;
        let want = if self.packed { self.channels() } else { 1 };
        if planes != want {
            return Err(NodeError::new(format!(
                "materials: {} listed, packed: {}, but the input image holds {planes} planes \
                 (a RayMarch with materials writes one a material)",
                self.materials.len(),
                self.packed
            )));
        }
        if self.packed {
            image = MemDesc::buffer_f32(plane);
        }
        let bins = self.table_or_err()?.weights.len();
        Ok(Describe {
            outputs: vec![(image, Stage::Frame)],
            scratch: vec![
                ("bin_weights", MemDesc::buffer_f32(bins)),
                ("bin_coeffs", MemDesc::buffer_f32(4 * bins)),
                // Stand-ins for the kernel's unused channel arguments.
                ("unused1", MemDesc::buffer_f32(1)),
                ("unused2", MemDesc::buffer_f32(1)),
                ("unused3", MemDesc::buffer_f32(1)),
            ],
            ..Describe::default()
        })
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let t = self.table_or_err()?;
        let coeffs: Vec<f32> = t.coeffs.iter().flatten().copied().collect();
        ctx.upload(
            ctx.scratch(0),
            HostBytes::from_vec(bytemuck::cast_slice(&t.weights).to_vec()),
        );
        ctx.upload(
            ctx.scratch(1),
            HostBytes::from_vec(bytemuck::cast_slice(&coeffs).to_vec()),
        );
        Ok(())
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_, Drr>) -> Result<(), NodeError> {
        let mut meta = *ctx
            .meta(ctx.input(0))
            .and_then(Meta::image)
            .ok_or_else(|| NodeError::new("image without a shape"))?;
        // A batch's images one after the other (and, packed, channel after channel).
        let n = meta.rows * meta.cols * super::frame_views(ctx)?.len();
        let t = self.table_or_err()?;
        let m = self.channels();
        let out = ctx.output(0);
        let mut args = vec![Arg::Write(out)];
        for k in 0..MAX_MATERIALS {
            args.push(Arg::Read(if k == 0 || (k < m && !self.packed) {
                ctx.input(k)
            } else {
                ctx.scratch(1 + k)
            }));
        }
        args.extend([
            Arg::U32(n as u32),
            Arg::U32(t.weights.len() as u32),
            Arg::Read(ctx.scratch(0)),
            Arg::Read(ctx.scratch(1)),
            Arg::F32(t.total),
        ]);
        let intensity = self.output == PolyOutput::Intensity;
        meta.kind = if intensity {
            ImageKind::Transmission
        } else {
            ImageKind::LineIntegral
        };
        ctx.launch(
            &phys::POLYCHROMATIC,
            vec![
                ("CHANNELS", m.to_string()),
                ("OUTPUT_INTENSITY", u8::from(intensity).to_string()),
                ("PACKED", u8::from(self.packed).to_string()),
            ],
            args,
            linear_global(n),
            Some([256, 1, 1]),
        );
        ctx.set_meta(out, n * 4, meta);
        Ok(())
    }
}
