//! What a benchmark run measures: sizes, views, sections and the throughput pipeline's layout.

use drr::brick::Model;
use drr::vocab::{On, Storage};

/// The paper's volume sizes (x, y, z voxels).
pub const PAPER_SIZES: [[usize; 3]; 6] = [
    [512, 512, 512],
    [1024, 512, 512],
    [1024, 1024, 512],
    [1024, 1024, 1024],
    [2048, 1024, 1024],
    [2048, 2048, 1024],
];

/// Attenuation of water used throughout (1/mm at 70 keV, as the default graph).
pub const MU_WATER: f64 = 0.0194;

/// What to run, and on what scenes.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub sizes: Vec<[usize; 3]>,
    /// Views in the gantry sweep (evenly over 360 degrees).
    pub angles: usize,
    pub detector: [usize; 2],
    pub throughput: bool,
    pub accuracy: bool,
    pub embedded: bool,
    pub peer: bool,
    /// Section 4 also runs both programs whole on this CT (`--ct`).
    pub ct: Option<std::path::PathBuf>,
    /// Section 5, registration sizes (registration.rs).
    pub registration: bool,
    /// Its detectors, CT-like volume, poses and views per batch frame.
    pub detectors: Vec<[usize; 2]>,
    pub ct_size: [usize; 3],
    pub registration_views: usize,
    pub batch: usize,
    /// Section 7 (only with `--only physics`).
    pub physics: bool,
    /// Smaller scenes everywhere (a first look in seconds rather than minutes).
    pub quick: bool,
    /// The throughput pipeline's march.
    pub model: Model,
    pub step_voxels: f32,
    pub storage: Storage,
    /// Poses in the embedded loop.
    pub poses: usize,
    /// A device set that would take longer than this for the sweep renders fewer views.
    pub max_config_s: f64,
    /// Writes a Chrome trace of each device set's sweep of the last size here.
    pub trace_dir: Option<std::path::PathBuf>,
    /// The throughput pipeline's downsampling (a speed mode matched to a detector coarser than
    /// the voxels), bricks per device and composite placement.
    pub layout: Layout,
    /// Registration trials per case (0: the section is not run).
    pub register_trials: usize,
    /// Its cases.
    pub register_cases: Vec<RegisterCase>,
}

/// A case of the registration trials (`--register-cases`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RegisterCase {
    /// The thorax phantom (128x128x96 at a 128² detector; --quick: 64x64x48 at 64²).
    Phantom,
    /// The CT-like volume of --ct-size at a 256² detector (--quick: 128x128x34 at 64²).
    Ct,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            sizes: PAPER_SIZES.to_vec(),
            angles: 36,
            detector: [512, 512],
            throughput: true,
            accuracy: true,
            embedded: true,
            peer: true,
            ct: None,
            registration: true,
            detectors: vec![[128, 128], [200, 200], [256, 256], [512, 512]],
            ct_size: [512, 512, 133],
            registration_views: 256,
            batch: 16,
            physics: false,
            quick: false,
            model: Model::Trilinear,
            step_voxels: 1.0,
            storage: Storage::I16,
            poses: 1000,
            max_config_s: 60.0,
            trace_dir: None,
            layout: Layout::default(),
            register_trials: 0,
            register_cases: vec![RegisterCase::Phantom, RegisterCase::Ct],
        }
    }
}

/// Parses `512^3`, `1024x512x512` or `paper`.
pub fn parse_sizes(s: &str) -> Result<Vec<[usize; 3]>, String> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if part == "paper" {
            out.extend(PAPER_SIZES);
            continue;
        }
        let dims: Vec<usize> = if let Some(n) = part.strip_suffix("^3") {
            let n = n
                .parse::<usize>()
                .map_err(|_| format!("\"{part}\": expected N^3 or XxYxZ"))?;
            vec![n; 3]
        } else {
            part.split('x')
                .map(|v| {
                    v.parse::<usize>()
                        .map_err(|_| format!("\"{part}\": expected N^3 or XxYxZ"))
                })
                .collect::<Result<_, _>>()?
        };
        if dims.len() != 3 || dims.iter().any(|&d| d == 0 || d > 65536) {
            return Err(format!("\"{part}\": three sizes from 1 to 65536 voxels"));
        }
        out.push([dims[0], dims[1], dims[2]]);
    }
    if out.is_empty() {
        Err(format!("\"{s}\" names no size"))
    } else {
        Ok(out)
    }
}

/// How the throughput pipeline spreads its work, past the march itself.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Average this many voxels per axis into one first (1: none).
    pub downsample: u32,
    /// Bricks on each device.
    pub bricks_per_device: u32,
    /// Where the tiles are added.
    pub composite: On,
}

impl Default for Layout {
    fn default() -> Self {
        Layout {
            downsample: 1,
            bricks_per_device: 1,
            composite: On::Auto,
        }
    }
}

/// Parses detector sizes: `128,200x150,512` (N is N x N; rows x columns).
pub fn parse_detectors(s: &str) -> Result<Vec<[usize; 2]>, String> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let dims: Vec<usize> = part
            .split('x')
            .map(|v| {
                v.parse::<usize>()
                    .map_err(|_| format!("\"{part}\": expected N or ROWSxCOLS pixels"))
            })
            .collect::<Result<_, _>>()?;
        let d = match dims[..] {
            [n] => [n, n],
            [r, c] => [r, c],
            _ => return Err(format!("\"{part}\": expected N or ROWSxCOLS pixels")),
        };
        if d.iter().any(|&n| n == 0 || n > 16384) {
            return Err(format!("\"{part}\": 1 to 16384 pixels a side"));
        }
        out.push(d);
    }
    if out.is_empty() {
        Err(format!("\"{s}\" names no detector size"))
    } else {
        Ok(out)
    }
}
