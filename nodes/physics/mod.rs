//! Physics on demand (issue 22): materials, spectra, detector response, noise and scatter, as a
//! library with float64 references. Today's monochromatic line integral stays the default and
//! costs nothing more; each piece here is used only when a scene asks for it.
//!
//! | file | job |
//! |---|---|
//! | `materials.rs` | HU thresholds or a label volume -> M <= 4 materials with densities (g/cm³), a float4 brick |
//! | `labels.rs` | label volumes: the label -> material mapping, grid and label checks, the CT coded by its labels |
//! | `integrals.rs` | float64 reference of the M-channel march: per pixel, M line integrals of density (g/cm³·mm) |
//! | `attenuation.rs` | μ/ρ(E) tables (NIST, shipped in `data/mu_rho/`), log-log interpolation, edges |
//! | `spectrum.rs` | tungsten spectra 60-120 kVp (SpekPy 2.5.4, `data/spectra/`) and user CSV spectra |
//! | `transmission.rs` | detector weighting, the spectrum in B bins, -ln(I/I0) in f64 and in the kernel's f32 loop |
//! | `noise.rs` | seeded Poisson and Gaussian electronic noise |
//! | `scatter.rs` | scatter-kernel superposition estimate (FFT) |
//! | `table.rs`, `error.rs` | the CSV reader shared by the tables, errors with file:line |
//! | `graph.rs` | the physics graph: the material march (or per-material branches), `Polychromatic`, the detector's ops |
//! | `render_tests.rs` | the graph rendered: analytic slabs, noise statistics, OpenCL vs CPU |
//!
//! The model per pixel: I/I0 = Σ_b w_b exp(-Σ_m c_bm L_m), L_m = ∫ρ_m dl in g/cm³·mm (what the
//! march sums), c_bm = 0.1 (μ/ρ)_m over bin b in cm²/g (0.1 cm/mm), w_b the bin's share of the
//! detector signal (S(E) η(E), times E if energy-integrating). With one bin, one material of
//! density ρ = 1 + HU/1000 and μ/ρ(E0) = 10 μ_water this is exactly today's `HuToMu` output
//! (tested against the renderer).
//!
//! # How it plugs into the graph
//!
//! `graph::apply_physics` rewrites a plain chain (what `drr render --spectrum/--scatter/--photons`
//! do; with none of them the graph is untouched and no physics node is planned):
//!
//! ```ron
//! "march":     RayMarch(..., materials: (upper_hu: [-800, 350], density: Schneider)),
//! "sum":       Composite(...),
//! "spectrum":  Polychromatic(spectrum: "120kVp", materials: ["air", "soft_tissue",
//!              "bone_cortical"], bins: 64, detector: EnergyIntegrating, output: Intensity,
//!              packed: true),
//! "detector":  GlobalFilter(ops: [Scatter(spr: 0.5, sigma_px: 30, source: SingleScatter),
//!              Noise(photons_per_pixel: 1e5, electronic_sigma: 5, seed: 1),
//!              LineIntegral(floor: 5e-6)]),
//! edges: [("split", "march"), ("march", "sum"), ("sum", "spectrum.channels"), ...]
//! ```
//!
//! - The march with `materials` (march.cl's MATERIALS, nodes/vocab/march_materials.rs) reads
//!   each sample's HU once, classifies it and adds its density into one of M planes: one pass,
//!   the plain march's fast paths kept. A graph with post-filters (one-plane tiles) gets one
//!   branch per material instead: `Material` (kernels/physics.cl `material_density`) turns the
//!   HU brick into one material's density, each marched on its own, into inputs `m0`.. of an
//!   unpacked `Polychromatic`.
//! - `Polychromatic` uploads `Bins::to_f32` once (B weights, B float4 coefficients) and runs
//!   `BinTable::line_integral` per pixel (`polychromatic`).
//! - `Scatter` takes its width in pixels; `ScatterWidth::DetectorMm` is converted with the
//!   detector's pixel pitch before the graph is built (square pixels: one σ in pixels).
//! - `Scatter` is the Gaussian case of `scatter.rs` as separable passes (truncated at 3σ, not
//!   the FFT reference's 4σ; the normalisation by 1 ⊗ g makes a uniform field exact either
//!   way); `Noise` is `noise::noisy_pixel` per pixel index (`noise`, in doubles: a device
//!   without cl_khr_fp64 has no noise kernel).
//! - Label volumes: the host codes the CT by its labels (`labels::code_labels`: each voxel's
//!   material in the binary exponent of its density, exact), and each branch's
//!   `LabelMaterial(index)` op (kernels/physics.cl `coded_density`) takes its material's
//!   density from that one volume, so the graph still decomposes one volume. The per-material
//!   marches take label volumes; pre-filter ops on HU before the materials are refused there.
//! - Under MPI the cluster sums partial images across ranks; `Polychromatic` is not linear, so
//!   a physics graph must render on one process.

pub mod attenuation;
pub mod error;
pub mod graph;
pub mod integrals;
pub mod labels;
pub mod materials;
pub mod noise;
pub mod scatter;
pub mod spectrum;
mod table;
pub mod transmission;

#[cfg(test)]
mod render_tests;
#[cfg(test)]
mod tests;

pub use attenuation::{Material, MuTable};
pub use error::PhysicsError;
pub use graph::{
    MaterialSource, NoiseOptions, PhysicsOptions, ScatterOptions, SpectralOptions, apply_physics,
    apply_physics_per_material,
};
pub use integrals::{LineModel, line_integrals};
pub use labels::LabelMaterials;
pub use materials::{DensityModel, LabelEntry, MaterialVolume};
pub use noise::Noise;
pub use scatter::{Scatter, ScatterKernel, ScatterSource, ScatterWidth};
pub use spectrum::Spectrum;
pub use transmission::{BinTable, Bins, Detector, DetectorKind, Efficiency, Output};
