//! Physics on demand (issue 22): materials, spectra, detector response, noise and scatter, as a
//! library with float64 references. Today's monochromatic line integral stays the default and
//! costs nothing more; each piece here is used only when a scene asks for it.
//!
//! | file | job |
//! |---|---|
//! | `materials.rs` | HU thresholds or a label volume -> M <= 4 materials with densities (g/cm³), a float4 brick |
//! | `integrals.rs` | float64 reference of the M-channel march: per pixel, M line integrals of density (g/cm³·mm) |
//! | `attenuation.rs` | μ/ρ(E) tables (NIST, shipped in `data/mu_rho/`), log-log interpolation, edges |
//! | `spectrum.rs` | tungsten spectra 60-120 kVp (SpekPy 2.5.4, `data/spectra/`) and user CSV spectra |
//! | `transmission.rs` | detector weighting, the spectrum in B bins, -ln(I/I0) in f64 and in the kernel's f32 loop |
//! | `noise.rs` | seeded Poisson and Gaussian electronic noise |
//! | `scatter.rs` | scatter-kernel superposition estimate (FFT) |
//! | `table.rs`, `error.rs` | the CSV reader shared by the tables, errors with file:line |
//!
//! The model per pixel: I/I0 = Σ_b w_b exp(-Σ_m c_bm L_m), L_m = ∫ρ_m dl in g/cm³·mm (what the
//! march sums), c_bm = 0.1 (μ/ρ)_m over bin b in cm²/g (0.1 cm/mm), w_b the bin's share of the
//! detector signal (S(E) η(E), times E if energy-integrating). With one bin, one material of
//! density ρ = 1 + HU/1000 and μ/ρ(E0) = 10 μ_water this is exactly today's `HuToMu` output
//! (tested against the renderer).
//!
//! # How it plugs into the graph (the next wave)
//!
//! ```ron
//! "mu":    PreFilter(ops: [Materials(names: ["air", "soft_tissue", "bone_cortical"],
//!                                    thresholds_hu: [-800, 350], density: Schneider)]),
//! "march": RayMarch(model: Trilinear, step_voxels: 0.5, channels: 3),
//! "film":  GlobalFilter(ops: [Polychromatic(spectrum: "120kVp", bins: 64,
//!                                           detector: EnergyIntegrating, output: Intensity),
//!                             Scatter(spr: 0.5, kernel: Gaussian(sigma_mm: 30), source: SingleScatter),
//!                             Noise(photons: 1e5, electronic_sigma: 5, seed: 1),
//!                             LineIntegral(floor: 1e-6)]),
//! ```
//!
//! - `Materials` is a PreFilter op replacing `HuToMu`: per voxel, `materials::from_thresholds`
//!   (or `Labels(file: ..., table: ...)`, the label volume decomposed into bricks beside the CT
//!   with the same halo). Its brick is a float4 3D image (CL_RGBA, CL_FLOAT; or CL_HALF_FLOAT,
//!   which the storage options already know for one channel), so the march's trilinear sampler
//!   interpolates all four channels in one fetch. Channels beyond M stay 0.
//! - `RayMarch(channels: M)`: march.cl gets `-D CHANNELS=M`; for M > 1 the sample is `float4`
//!   (`read_imagef` returns it already; the buffer path loads `vload4`), the accumulator is a
//!   float4 (Kahan per component, or the double path per component), the tile holds M floats per
//!   pixel (planar: M tiles of rows x cols, so `Composite` adds them unchanged as M x the
//!   length). Occupancy uses the max over channels of |value| (the sum of densities is what is
//!   empty or not). The cost grows with M through memory (4x the bytes of a float brick for
//!   float4; a texture fetch of float4 costs about one fetch on GPUs), not with the bins.
//! - `Polychromatic` is a GlobalFilter op on the composited M-channel image: the host builds
//!   `Bins` once per (spectrum, detector, materials, bins) and uploads two constant arrays
//!   (B weights, B float4 coefficients); the kernel is `BinTable::line_integral` per pixel
//!   (2 B float4 dot products and B exp): for 512² x 64 bins about 17 M exp per frame, an
//!   estimate of tens of microseconds on a current GPU, small beside the march (to be measured
//!   by the benchmark below). Its output is 1 channel, so everything downstream (window, PNG,
//!   f32 raw) is unchanged. Option checks name fields (`bins`, `spectrum`), the CLI maps them
//!   to flags.
//! - `Scatter` and `Noise` are GlobalFilter ops on the intensity, first on the host (FFT and
//!   ChaCha as here), later as kernels: noise with a counter-based generator (Philox keyed by
//!   seed, pixel) in place of ChaCha's stream per row, which changes the draws, so its pinned
//!   values would be re-pinned; scatter as a downsampled separable blur for the Gaussian.
//!   `LineIntegral(floor)` turns the noisy intensity back into -ln(I/I0).
//! - CLI: `--spectrum 120kVp|FILE.csv` (implies `--materials` with the defaults), `--bins 64`,
//!   `--materials air,soft_tissue,bone_cortical[:-800,350]` or `--labels FILE --label-table
//!   FILE`, `--density schneider|linear`, `--detector integrating|counting[:csi=0.6mm]`,
//!   `--photons N [--electronic-sigma S] [--seed K]`, `--scatter SPR[:gauss=30mm]`. Each flag
//!   edits the graph (as `--exponential` adds BeerLambert today) and `--plan` shows the result.
//! - Pruning: with none of these the graph is today's (HuToMu, one channel, no global op): no
//!   CHANNELS define, no tables uploaded, nothing run. `Noise` without `Scatter` skips the FFT;
//!   `Polychromatic` with one bin and one material is still run (it is exact), but a plan check
//!   may fold it into HuToMu's scale.
//! - Benchmark: `drr bench --physics`: the thorax at the paper's sizes, 512² detector,
//!   monochromatic (HuToMu, 1 channel) against 3 materials x 64 bins (Materials, march with
//!   CHANNELS=3, Polychromatic), same poses and devices, frames/s and the ratio, goal <= 1.5x;
//!   the accuracy column compares the polychromatic image against `Bins::exact` over
//!   `integrals::line_integrals` (f64). DeepDRR on the same card where its CuPy installs.

pub mod attenuation;
pub mod error;
pub mod graph;
pub mod integrals;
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
pub use graph::{NoiseOptions, PhysicsOptions, ScatterOptions, SpectralOptions, apply_physics};
pub use integrals::{LineModel, line_integrals};
pub use materials::{DensityModel, LabelEntry, MaterialVolume};
pub use noise::Noise;
pub use scatter::{Scatter, ScatterKernel, ScatterSource};
pub use spectrum::Spectrum;
pub use transmission::{BinTable, Bins, Detector, DetectorKind, Efficiency, Output};
