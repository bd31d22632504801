//! What a benchmark run reports: a row per measured configuration, each section's results, and
//! where and when it ran (printed as tables by `print.rs`, written as JSON by `--json`).

use std::process::Command;

use drr::engine::DeviceInfo;
use serde::{Deserialize, Serialize};

use super::options::BenchOptions;

/// Median, min and max of a sample.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Stats {
    pub median: f64,
    pub min: f64,
    pub max: f64,
}

impl Stats {
    pub fn of(v: &[f64]) -> Stats {
        if v.is_empty() {
            return Stats::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let median = if n % 2 == 1 {
            s[n / 2]
        } else {
            (s[n / 2 - 1] + s[n / 2]) / 2.0
        };
        Stats {
            median,
            min: s[0],
            max: s[n - 1],
        }
    }
}

/// A node's share of a device's busy time.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NodeShare {
    pub device: String,
    pub node: String,
    pub share: f64,
}

/// One device set and policy over one volume size (section 1).
#[derive(Clone, Debug, Serialize)]
pub struct ThroughputRow {
    pub size: [usize; 3],
    pub devices: String,
    pub policy: String,
    pub views: usize,
    pub fps: Stats,
    pub frame_ms: Stats,
    /// The same views through `Renderer::render_views` (two frames in flight): views over
    /// the sweep's wall time. None where it was not measured (MPI rows).
    pub overlapped_fps: Option<f64>,
    /// The same sweep view by view: 1 / the time from one view's image to the next (the first
    /// from the sweep's start), median, min and max.
    pub overlapped_view_fps: Option<Stats>,
    pub upload_s: f64,
    /// Resident bytes per device after setup.
    pub memory_bytes: Vec<(String, u64)>,
    /// Share of each device's busy time per node (the paper's Fig. 5).
    pub nodes: Vec<NodeShare>,
    /// Share of render time per device.
    pub device_share: Vec<(String, f64)>,
    pub bricks: usize,
    /// Samples (or cells) the march evaluates per frame, estimated on a subsampled detector at
    /// the sweep's first angle, and the resulting rate at the median fps.
    pub samples_per_frame: f64,
    pub gsamples_per_s: f64,
    pub note: String,
    /// Across MPI ranks (`mpirun -np N drr bench`): where the devices are and what compositing
    /// costs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mpi: Option<ClusterCost>,
}

/// A throughput row's cluster side, measured at rank 0.
#[derive(Clone, Debug, Serialize)]
pub struct ClusterCost {
    pub ranks: usize,
    /// Each device of the set (labels of the whole cluster) and its rank.
    pub device_ranks: Vec<(String, usize)>,
    pub scheme: String,
    /// Per frame, from the last partial image being ready to the sum on rank 0 (ms).
    pub composite_ms: Stats,
    /// Rank 0's exchange (waiting included), adding and collecting the bands: medians, ms.
    pub exchange_ms: f64,
    pub sum_ms: f64,
    pub collect_ms: f64,
    /// Pixel data rank 0 received per frame (median, KiB).
    pub kib_in: f64,
}

/// A configuration that could not run, and why.
#[derive(Clone, Debug, Serialize)]
pub struct Skipped {
    pub size: [usize; 3],
    pub devices: String,
    pub reason: String,
}

/// One ray model, step and storage on one scene (section 2).
#[derive(Clone, Debug, Serialize)]
pub struct AccuracyRow {
    pub scene: String,
    pub model: String,
    pub step_voxels: Option<f32>,
    pub storage: String,
    pub devices: String,
    pub fps: f64,
    pub max_abs: f64,
    pub rms_rel: f64,
    pub psnr_db: f64,
}

/// The embedded pose loop (section 3).
#[derive(Clone, Debug, Serialize)]
pub struct LoopReport {
    pub poses: usize,
    pub devices: String,
    pub fps: f64,
    pub frame_ms: Stats,
    /// Wall time per frame beyond the busiest device's command time.
    pub overhead_ms: Stats,
    /// Normalised cross-correlation with the target at the first and best poses.
    pub ncc_first: f64,
    pub ncc_best: f64,
}

/// drr against plastimatch on one ray model (section 4).
#[derive(Clone, Debug, Serialize)]
pub struct PeerRow {
    pub ours: String,
    pub theirs: String,
    pub devices: String,
    pub our_frame_ms: f64,
    pub their_frame_ms: f64,
    /// Their time per frame over ours: above 1, drr is faster.
    pub speedup: f64,
    /// Largest |difference| over the image maximum.
    pub max_rel_diff: f64,
    pub rms_rel_diff: f64,
}

/// Everything a run measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BenchReport {
    pub date: String,
    pub host: String,
    pub devices: Vec<String>,
    pub options: String,
    pub throughput: Vec<ThroughputRow>,
    pub skipped: Vec<Skipped>,
    pub accuracy: Vec<AccuracyRow>,
    pub embedded: Option<LoopReport>,
    pub peer: Vec<PeerRow>,
    pub peer_skipped: Option<String>,
    /// Section 4 with `--ct`: whole processes on a real CT.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub peer_ct: Vec<super::peer_ct::PeerCtRow>,
    pub registration: Vec<super::registration::RegistrationRow>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub register: Option<Vec<super::register::RegisterRow>>,
    /// Sections asked for but not run, and why (under mpirun).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub not_run: Vec<String>,
    /// Section 5: each physics stage's frame time against the plain DRR.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub physics: Vec<PhysicsRow>,
}

/// One physics stage over one volume size (section 5).
#[derive(Clone, Debug, Serialize)]
pub struct PhysicsRow {
    pub size: [usize; 3],
    pub stage: String,
    pub ms: Stats,
    pub ratio_to_plain: f64,
}

impl BenchReport {
    /// An empty report of a run on `devices` (as listed) with `opts`, dated today.
    pub fn new(devices: Vec<String>, opts: &BenchOptions) -> BenchReport {
        BenchReport {
            date: today(),
            host: host_name(),
            devices,
            options: format!("{opts:?}"),
            ..BenchReport::default()
        }
    }
}

/// A device set's name in the tables: `gpu0+cpu1`.
pub fn label(devices: &[DeviceInfo]) -> String {
    devices
        .iter()
        .map(|d| d.label())
        .collect::<Vec<_>>()
        .join("+")
}

fn today() -> String {
    Command::new("date")
        .arg("+%Y-%m-%d")
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

/// This host's CPU model and core count.
pub fn host_name() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores")
}
