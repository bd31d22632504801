//! Device ranks: how fast each device renders, measured by a short calibration render on the
//! device alone (rays per second through a small phantom brick), or estimated from compute
//! units x clock when that fails. Load-balanced bricks are sized by rank.

use std::sync::Arc;

use drr_engine::{Backend, DeviceInfo, Executor, Frame, Queue};

use crate::geometry::ConeBeam;
use crate::render::{DrrError, Renderer, Setup};

#[derive(Clone, Debug)]
pub struct DeviceRank {
    pub device: DeviceInfo,
    /// Measured rays per second, if calibration ran.
    pub rays_per_s: Option<f64>,
    /// Compute units x clock x lanes: the fallback.
    pub nominal: f64,
    pub note: Option<String>,
}

/// Whether a launch is a ray march: the scalar kernel or the eight-lane one CPUs run.
pub fn is_march(what: &str) -> bool {
    what == "march" || what == "march_lanes"
}

/// Device time (ns) of each device's ray marching in a frame.
pub fn march_time_by_device(frame: &Frame) -> Vec<(usize, u64)> {
    let mut out: Vec<(usize, u64)> = Vec::new();
    for r in &frame.records {
        let (Queue::Device(d, _), Some(t)) = (r.queue, r.device) else {
            continue;
        };
        if !is_march(&r.what) {
            continue;
        }
        let dur = t.end_ns.saturating_sub(t.start_ns);
        match out.iter_mut().find(|(k, _)| *k == d.0) {
            Some((_, v)) => *v += dur,
            None => out.push((d.0, dur)),
        }
    }
    out
}

const GRAPH: &str = r#"(version: 1, nodes: {
    "split": Decompose(policy: Equal),
    "march": RayMarch(model: Trilinear, step_voxels: 1.0, sampler: Auto),
    "sum": Composite(),
}, edges: [("split", "march"), ("march", "sum")])"#;

/// Ranks `devices` with a calibration render on each (a 64 x 64 x 40 phantom onto 64 x 64
/// pixels, the median of three frames after a warm-up).
pub fn calibrate<B: Backend>(exec: &Executor<B>, devices: &[DeviceInfo]) -> Vec<DeviceRank> {
    let graph =
        Arc::new(crate::parse_graph("calibration", GRAPH).expect("the calibration graph is valid"));
    let volume =
        Arc::new(crate::phantom::thorax([64, 64, 40]).mu_from_hu(crate::scene::MU_WATER_PER_MM));
    let view = ConeBeam {
        dim: [64, 64],
        gantry_angle_deg: 30.0,
        ..ConeBeam::default()
    };
    let p = view.projection();
    devices
        .iter()
        .map(|d| {
            let nominal = d.nominal_rate();
            let measure = || -> Result<f64, DrrError> {
                let setup = Setup {
                    max_detector: view.dim,
                    devices: Some(std::slice::from_ref(d)),
                    weights: Some(vec![1.0]),
                    ..Setup::default()
                };
                let mut r = Renderer::with(exec, graph.clone(), volume.clone(), setup)?;
                r.render(&p)?;
                let mut ns = Vec::new();
                for _ in 0..3 {
                    let (_, f) = r.render_frame(&p)?;
                    ns.push(
                        march_time_by_device(&f)
                            .iter()
                            .map(|x| x.1)
                            .sum::<u64>()
                            .max(1),
                    );
                }
                ns.sort_unstable();
                Ok((view.dim[0] * view.dim[1]) as f64 / (ns[1] as f64 * 1e-9))
            };
            match measure() {
                Ok(rps) => DeviceRank {
                    device: d.clone(),
                    rays_per_s: Some(rps),
                    nominal,
                    note: None,
                },
                Err(e) => DeviceRank {
                    device: d.clone(),
                    rays_per_s: None,
                    nominal,
                    note: Some(e.to_string()),
                },
            }
        })
        .collect()
}

/// Weights for bricks from ranks: measured rays/s when every device was measured, else the
/// nominal rates (the two are not comparable, so they are never mixed).
pub fn weights(ranks: &[DeviceRank]) -> Vec<f64> {
    if ranks.iter().all(|r| r.rays_per_s.is_some()) {
        ranks.iter().map(|r| r.rays_per_s.unwrap_or(1.0)).collect()
    } else {
        ranks.iter().map(|r| r.nominal).collect()
    }
}
