//! Shared helpers for the integration tests.
#![allow(dead_code)]

pub mod binary;
pub mod child;
pub mod compress;
pub mod dense;
pub mod dicom;
pub mod header;
pub mod nifti;
pub mod peak;

pub(crate) use child::in_child;

use std::sync::{Arc, Mutex};

use drr::engine::backend::opencl::OpenClBackend;
use drr::engine::backend::sim::{SimBackend, SimDevice};
use drr::engine::{Backend, Executor};
use drr::geometry::{Projection, Source, Vec3};
use drr::{Image, Renderer, Units, Volume};

/// A volume in 1/mm with voxel (0,0,0) at `origin_mm`.
pub fn volume(
    dims: [usize; 3],
    spacing_mm: [f64; 3],
    origin_mm: Vec3,
    f: impl Fn(usize, usize, usize) -> f32,
) -> Arc<Volume> {
    let mut data = Vec::with_capacity(dims.iter().product());
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                data.push(f(x, y, z));
            }
        }
    }
    Arc::new(
        Volume::new(
            dims,
            spacing_mm,
            origin_mm,
            Volume::identity_direction(),
            Units::MuPerMm,
            data,
        )
        .unwrap(),
    )
}

/// A smooth positive field plus speckle (so errors at seams and halos would show), in 1/mm.
pub fn speckled(dims: [usize; 3], spacing_mm: [f64; 3], origin_mm: Vec3) -> Arc<Volume> {
    volume(dims, spacing_mm, origin_mm, |x, y, z| {
        let h = ((x * 7 + y * 13 + z * 29) % 17) as f32 / 17.0;
        0.01 + 0.02 * h + 0.005 * ((x as f32 * 0.3).sin() + (z as f32 * 0.2).cos())
    })
}

/// Cone-beam views at `angles_deg` (source 300 mm, detector 500 mm from the source).
pub fn cone_views(
    angles_deg: &[f64],
    dim: [usize; 2],
    detector_size_mm: [f64; 2],
) -> Vec<Projection> {
    angles_deg
        .iter()
        .map(|&a| {
            drr::ConeBeam {
                dim,
                detector_size_mm,
                gantry_angle_deg: a,
                sad_mm: 300.0,
                sid_mm: 500.0,
                ..drr::ConeBeam::default()
            }
            .projection()
        })
        .collect()
}

/// Graph text for a plain march: `bricks` bricks per device, no filters.
pub fn march_graph(
    model: &str,
    step_voxels: f32,
    bricks_per_device: usize,
    sampler: &str,
) -> String {
    format!(
        r#"(version: 1, nodes: {{
            "split": Decompose(bricks_per_device: {bricks_per_device}),
            "march": RayMarch(model: {model}, step_voxels: {step_voxels}, sampler: {sampler}),
            "sum": Composite(),
        }}, edges: [("split", "march"), ("march", "sum")])"#
    )
}

pub fn render<B: Backend>(
    exec: &Executor<B>,
    graph: &str,
    volume: &Arc<Volume>,
    proj: &Projection,
) -> Image {
    let graph = Arc::new(drr::parse_graph("test", graph).unwrap());
    let mut r = Renderer::new(exec, graph, volume.clone(), [proj.rows, proj.cols]).unwrap();
    r.render(proj).unwrap()
}

pub fn sim(n: usize) -> Executor<SimBackend> {
    drr::open_simulated(
        (0..n)
            .map(|i| SimDevice::cpu(&format!("sim{i}")).context(0))
            .collect(),
    )
}

/// The OpenCL devices of this machine. A missing platform fails the test, unless
/// DRR_SKIP_OPENCL=1 says to skip it (printed).
pub fn opencl() -> Option<Executor<OpenClBackend>> {
    match open_opencl(&|_| true) {
        Ok(b) => Some(Executor::new(b)),
        Err(e) if std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1") => {
            eprintln!("skipped (DRR_SKIP_OPENCL=1): {e}");
            None
        }
        Err(e) => panic!(
            "no OpenCL device ({e}); install pocl-opencl-icd, or set DRR_SKIP_OPENCL=1 to skip"
        ),
    }
}

/// The environment of a test that needs two PoCL devices, for [`in_child!`]: PoCL reads it
/// once per process.
pub const TWO_POCL_DEVICES: &[(&str, &str)] = &[("POCL_DEVICES", "pthread pthread")];

/// The first OpenCL device only.
pub fn opencl_one() -> Option<Executor<OpenClBackend>> {
    opencl()?;
    Some(Executor::new(open_opencl(&|d| d.id.0 == 0).unwrap()))
}

/// One open at a time: the tests of this binary open OpenCL side by side, and concurrent
/// first calls into the ICD loader can miss PoCL's devices (see faults_opencl.rs).
fn open_opencl(
    keep: &dyn Fn(&drr::engine::DeviceInfo) -> bool,
) -> Result<OpenClBackend, drr::engine::backend::opencl::OpenError> {
    static OPEN: Mutex<()> = Mutex::new(());
    let _one = OPEN.lock().unwrap_or_else(|e| e.into_inner());
    OpenClBackend::open(keep)
}

/// Parallel rays along `dir` onto a detector of rows x cols pixels of `pitch_mm`, centred at
/// `centre` and spanned by unit vectors `u` (columns) and `v` (rows).
pub fn parallel(
    dir: Vec3,
    centre: Vec3,
    u: Vec3,
    v: Vec3,
    rows: usize,
    cols: usize,
    pitch_mm: f64,
) -> Projection {
    let cu = (cols as f64 - 1.0) / 2.0;
    let cv = (rows as f64 - 1.0) / 2.0;
    let p00 = [0, 1, 2].map(|k| centre[k] - cu * pitch_mm * u[k] - cv * pitch_mm * v[k]);
    Projection {
        rows,
        cols,
        source: Source::Direction(drr::geometry::normalize(dir)),
        pixel00_in_world: p00,
        col_step_in_world: u.map(|x| x * pitch_mm),
        row_step_in_world: v.map(|x| x * pitch_mm),
    }
}

/// Largest absolute difference between two images of the same shape.
pub fn max_abs_diff(a: &Image, b: &Image) -> f32 {
    assert_eq!((a.rows, a.cols), (b.rows, b.cols));
    a.data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}
