//! The OpenCL kernels (kernels/*.cl, embedded and labelled by file name) and their CPU
//! references. A reference mirrors its kernel operation for operation in f32, so the host queue,
//! the simulated backend and an OpenCL device compute the same image.

pub mod composite;
pub mod filters;
pub mod guard;
pub mod march;
pub mod physics;
pub mod similarity;
pub mod smooth;

pub use march::{MarchArgs, MarchMaterialArgs, MarchModel, MarchView, march_pixel};

use drr_engine::{CpuLaunch, KernelDef, ProgramSource};

pub static MARCH_CL: ProgramSource = ProgramSource {
    file: "march.cl",
    text: include_str!("../../kernels/march.cl"),
};
pub static FILTERS_CL: ProgramSource = ProgramSource {
    file: "filters.cl",
    text: include_str!("../../kernels/filters.cl"),
};
pub static SMOOTH_CL: ProgramSource = ProgramSource {
    file: "smooth.cl",
    text: include_str!("../../kernels/smooth.cl"),
};
pub static COMPOSITE_CL: ProgramSource = ProgramSource {
    file: "composite.cl",
    text: include_str!("../../kernels/composite.cl"),
};
pub static GUARD_CL: ProgramSource = ProgramSource {
    file: "guard.cl",
    text: include_str!("../../kernels/guard.cl"),
};
pub static SIMILARITY_CL: ProgramSource = ProgramSource {
    file: "similarity.cl",
    text: include_str!("../../kernels/similarity.cl"),
};

pub static MARCH: KernelDef = KernelDef {
    program: &MARCH_CL,
    entry: "march",
    cpu: march::march_cpu,
};
/// `march` in eight SIMD lanes (CPU devices with doubles; SAMPLER=0, ACC_DOUBLE=1): the same
/// result per pixel, one work item per eight columns.
pub static MARCH_LANES: KernelDef = KernelDef {
    program: &MARCH_CL,
    entry: "march_lanes",
    cpu: march::march_cpu,
};
pub static OCCUPANCY: KernelDef = KernelDef {
    program: &MARCH_CL,
    entry: "occupancy",
    cpu: march::occupancy_cpu,
};
pub static OCC_DISTANCE: KernelDef = KernelDef {
    program: &MARCH_CL,
    entry: "occ_distance",
    cpu: march::occ_distance_cpu,
};
pub static ABS_MAX: KernelDef = KernelDef {
    program: &MARCH_CL,
    entry: "abs_max",
    cpu: march::abs_max_cpu,
};
pub static QUANTIZE: KernelDef = KernelDef {
    program: &MARCH_CL,
    entry: "quantize",
    cpu: march::quantize_cpu,
};
pub static HU_TO_MU: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "hu_to_mu",
    cpu: filters::hu_to_mu_cpu,
};
pub static GAIN_OFFSET: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "gain_offset",
    cpu: filters::gain_offset_cpu,
};
pub static BEER_LAMBERT: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "beer_lambert",
    cpu: filters::beer_lambert_cpu,
};
pub static INVERT: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "invert",
    cpu: filters::invert_cpu,
};
pub static WINDOW16: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "window16",
    cpu: filters::window16_cpu,
};
pub static MIN_MAX: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "min_max",
    cpu: filters::min_max_cpu,
};
pub static THRESHOLD: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "threshold",
    cpu: filters::threshold_cpu,
};
pub static CLAMP_RANGE: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "clamp_range",
    cpu: filters::clamp_range_cpu,
};
pub static UNIT_WINDOW: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "unit_window",
    cpu: filters::unit_window_cpu,
};
pub static GAMMA_CURVE: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "gamma_curve",
    cpu: filters::gamma_curve_cpu,
};
pub static GAUSS3D_PASS: KernelDef = KernelDef {
    program: &SMOOTH_CL,
    entry: "gauss3d_pass",
    cpu: smooth::gauss3d_pass_cpu,
};
pub static DOWNSAMPLE3D: KernelDef = KernelDef {
    program: &SMOOTH_CL,
    entry: "downsample3d",
    cpu: smooth::downsample3d_cpu,
};
pub static GAUSS2D_PASS: KernelDef = KernelDef {
    program: &SMOOTH_CL,
    entry: "gauss2d_pass",
    cpu: smooth::gauss2d_pass_cpu,
};
pub static BLOCK_MIN: KernelDef = KernelDef {
    program: &GUARD_CL,
    entry: "block_min",
    cpu: guard::block_min_cpu,
};
pub static PICK: KernelDef = KernelDef {
    program: &GUARD_CL,
    entry: "pick",
    cpu: guard::pick_cpu,
};
pub static ZERO: KernelDef = KernelDef {
    program: &COMPOSITE_CL,
    entry: "zero",
    cpu: composite::zero_cpu,
};
pub static ACCUMULATE: KernelDef = KernelDef {
    program: &COMPOSITE_CL,
    entry: "accumulate",
    cpu: composite::accumulate_cpu,
};
pub static PLACE: KernelDef = KernelDef {
    program: &COMPOSITE_CL,
    entry: "place",
    cpu: composite::place_cpu,
};
pub static MOMENTS: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "moments",
    cpu: similarity::moments_cpu,
};
pub static SOBEL: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "sobel",
    cpu: similarity::sobel_cpu,
};
pub static PATCH_NCC: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "patch_ncc",
    cpu: similarity::patch_ncc_cpu,
};
pub static MASKED_RANGE: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "masked_range",
    cpu: similarity::masked_range_cpu,
};
pub static JOINT_HISTOGRAM: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "joint_histogram",
    cpu: similarity::joint_histogram_cpu,
};
pub static HIST_REDUCE: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "hist_reduce",
    cpu: similarity::hist_reduce_cpu,
};
pub static RESIDUAL: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "residual",
    cpu: similarity::residual_cpu,
};

/// Every kernel, for build checks.
pub static ALL: &[&KernelDef] = &[
    &MARCH,
    &OCCUPANCY,
    &OCC_DISTANCE,
    &ABS_MAX,
    &QUANTIZE,
    &HU_TO_MU,
    &GAIN_OFFSET,
    &BEER_LAMBERT,
    &INVERT,
    &WINDOW16,
    &MIN_MAX,
    &ZERO,
    &ACCUMULATE,
    &PLACE,
    &THRESHOLD,
    &CLAMP_RANGE,
    &UNIT_WINDOW,
    &GAMMA_CURVE,
    &GAUSS3D_PASS,
    &DOWNSAMPLE3D,
    &GAUSS2D_PASS,
    &BLOCK_MIN,
    &PICK,
    &MOMENTS,
    &SOBEL,
    &PATCH_NCC,
    &MASKED_RANGE,
    &JOINT_HISTOGRAM,
    &HIST_REDUCE,
    &RESIDUAL,
    &physics::MATERIAL_DENSITY,
    &physics::CODED_DENSITY,
    &physics::POLYCHROMATIC,
    &physics::SCATTER_SOURCE,
    &physics::SCATTER_ADD,
    &physics::LINE_INTEGRAL_OF,
    &physics::NOISE,
];

pub(crate) fn define_int(l: &CpuLaunch<'_>, name: &str, default: i64) -> Result<i64, String> {
    match l.define(name) {
        None => Ok(default),
        Some(v) => v
            .parse()
            .map_err(|_| format!("define {name}={v} is not an integer")),
    }
}
