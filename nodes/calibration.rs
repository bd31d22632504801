//! Device calibration: how fast each device renders, measured by a short render on the device
//! alone (rays per second through a small phantom), or estimated from compute units x clock
//! when that fails. Load-balanced bricks are sized by it.
//!
//! This module says what is rendered and how it is timed; the rendering is the caller's
//! ([`crate::render::calibrate`] renders through a [`Renderer`](crate::Renderer)), so the
//! calibration sits below the renderer that uses it.

use std::fmt::Display;
use std::sync::Arc;

use drr_engine::{DeviceInfo, Frame, Graph, Queue};

use crate::geometry::{ConeBeam, Projection};
use crate::vocab::{Drr, DrrNode};
use crate::volume::Volume;

/// How fast a device renders.
#[derive(Clone, Debug)]
pub struct DeviceSpeed {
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
pub fn march_time_by_device(frame: &Frame<Drr>) -> Vec<(usize, u64)> {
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

/// What every device renders alone: a 64 x 64 x 40 phantom (in 1/mm) onto 64 x 64 pixels.
pub struct Probe {
    pub graph: Arc<Graph<DrrNode>>,
    pub volume: Arc<Volume>,
    pub projection: Projection,
    /// Frames timed after a warm-up frame (the median counts).
    pub frames: usize,
}

impl Probe {
    fn new() -> Probe {
        let graph =
            Arc::new(Graph::parse("calibration", GRAPH).expect("the calibration graph is valid"));
        let volume = Arc::new(
            crate::phantom::thorax([64, 64, 40]).mu_from_hu(crate::volume::MU_WATER_PER_MM),
        );
        let projection = ConeBeam {
            dim: [64, 64],
            gantry_angle_deg: 30.0,
            ..ConeBeam::default()
        }
        .projection();
        Probe {
            graph,
            volume,
            projection,
            frames: 3,
        }
    }

    /// The detector (rows, cols).
    pub fn detector(&self) -> [usize; 2] {
        [self.projection.rows, self.projection.cols]
    }

    /// Rays per second of the median timed frame (its march time on the device).
    fn rays_per_s(&self, frames: &[Frame<Drr>]) -> f64 {
        let mut ns: Vec<u64> = frames
            .iter()
            .map(|f| {
                march_time_by_device(f)
                    .iter()
                    .map(|x| x.1)
                    .sum::<u64>()
                    .max(1)
            })
            .collect();
        ns.sort_unstable();
        let median = ns.get(ns.len() / 2).copied().unwrap_or(1);
        (self.projection.rows * self.projection.cols) as f64 / (median as f64 * 1e-9)
    }
}

/// Measures each of `devices` with `render(probe, device)`, which renders the probe on that
/// device alone, a warm-up frame and then `probe.frames` timed frames, and returns the timed
/// frames. A device whose render fails keeps only its nominal rate, the error as its note.
pub fn calibrate<E: Display>(
    devices: &[DeviceInfo],
    mut render: impl FnMut(&Probe, &DeviceInfo) -> Result<Vec<Frame<Drr>>, E>,
) -> Vec<DeviceSpeed> {
    let probe = Probe::new();
    devices
        .iter()
        .map(|d| {
            let (rays_per_s, note) = match render(&probe, d) {
                Ok(frames) => (Some(probe.rays_per_s(&frames)), None),
                Err(e) => (None, Some(e.to_string())),
            };
            DeviceSpeed {
                device: d.clone(),
                rays_per_s,
                nominal: d.nominal_rate(),
                note,
            }
        })
        .collect()
}

/// Weights for bricks from device speeds: measured rays/s when every device was measured, else
/// the nominal rates (the two are not comparable, so they are never mixed).
pub fn weights(speeds: &[DeviceSpeed]) -> Vec<f64> {
    if speeds.iter().all(|r| r.rays_per_s.is_some()) {
        speeds.iter().map(|r| r.rays_per_s.unwrap_or(1.0)).collect()
    } else {
        speeds.iter().map(|r| r.nominal).collect()
    }
}
