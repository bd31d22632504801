//! The scene of the balancing and fault tests (balancing.rs, faults.rs): a dense volume, positive
//! everywhere (so every block is solid), one cone-beam view of it, and the image one simulated
//! device renders of it in one brick, which every split and recovery is compared with.

use std::sync::Arc;

use drr::engine::Executor;
use drr::engine::backend::sim::{SimBackend, SimDevice};
use drr::{ConeBeam, Image, Projection, Setup, Volume};

use super::{march_graph, max_abs_diff, render, sim, volume};

pub const DIMS: [usize; 3] = [40, 36, 30];
/// The volume's float32 voxels.
pub const VOLUME_BYTES: u64 = (DIMS[0] * DIMS[1] * DIMS[2] * 4) as u64;
/// The detector of [`view`].
pub const DETECTOR: [usize; 2] = [40, 44];

/// Simulated CPUs in one context, `(speed, memory_bytes)` each.
pub fn sim_devices(specs: &[(f64, u64)]) -> Executor<SimBackend> {
    drr::open_simulated(
        specs
            .iter()
            .enumerate()
            .map(|(i, &(speed, memory_bytes))| {
                SimDevice::cpu(&format!("sim{i}"))
                    .speed(speed)
                    .memory(memory_bytes)
                    .context(0)
            })
            .collect(),
    )
}

/// Decompose (with `decompose`'s fields), a march of `model`, the composite.
pub fn graph(decompose: &str, model: &str) -> Arc<drr::DrrGraph> {
    let text = format!(
        r#"(version: 1, nodes: {{
            "split": Decompose({decompose}),
            "march": RayMarch(model: {model}, step_voxels: 0.7),
            "sum": Composite(),
        }}, edges: [("split", "march"), ("march", "sum")])"#
    );
    Arc::new(drr::parse_graph("dense", &text).unwrap())
}

pub fn vol() -> Arc<Volume> {
    volume(DIMS, [1.0; 3], [-20.0, -18.0, -15.0], |x, y, z| {
        0.01 + 0.001 * ((x * 3 + y * 5 + z * 7) % 13) as f32
    })
}

pub fn view() -> Projection {
    view_on(DETECTOR)
}

/// The same view on a detector of `dim` pixels (the same size in mm).
pub fn view_on(dim: [usize; 2]) -> Projection {
    ConeBeam {
        sad_mm: 300.0,
        sid_mm: 500.0,
        dim,
        detector_size_mm: [120.0, 130.0],
        gantry_angle_deg: 35.0,
        ..ConeBeam::default()
    }
    .projection()
}

/// A setup for [`view`]'s detector.
pub fn setup() -> Setup<'static> {
    Setup {
        max_detector: DETECTOR,
        ..Setup::default()
    }
}

/// [`view`] by one simulated device, one brick, the trilinear march.
pub fn reference() -> Image {
    reference_of(&view())
}

/// `p` by one simulated device, one brick, the trilinear march.
pub fn reference_of(p: &Projection) -> Image {
    render(
        &sim(1),
        &march_graph("Trilinear", 0.7, 1, "Buffer"),
        &vol(),
        p,
    )
}

/// `a` is `b`, a non-empty image, but for the summation order of `bricks` bricks: within 4 n
/// ulp of the image maximum (tests/it/decomposition.rs).
#[track_caller]
pub fn same(a: &Image, b: &Image, bricks: usize) {
    assert!(b.max() > 0.0);
    let tol = 4.0 * bricks.max(1) as f32 * f32::EPSILON * b.max();
    assert!(
        max_abs_diff(a, b) <= tol,
        "difference {} > {tol}",
        max_abs_diff(a, b)
    );
}
