//! The command line's types (clap) and the parsers of its values.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use drr::phantom;

#[derive(Parser)]
#[command(
    name = "drr",
    version,
    about = "Digitally reconstructed radiographs on every OpenCL device at once"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

// Parsed once per process: the render variant's size costs nothing worth a Box.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
pub enum Command {
    /// Render DRRs of a CT volume (-I: NIfTI, DICOM, MetaImage, NRRD) or of the built-in
    /// thorax phantom through a pipeline graph.
    Render(Box<RenderArgs>),
    /// List every OpenCL platform and device.
    Devices,
    /// Benchmark: throughput over volume sizes and device sets, speed against accuracy per ray
    /// model, an embedded registration loop, and plastimatch on the same scene.
    Bench(BenchArgs),
    /// Check a graph file and print its plan.
    Validate {
        /// Graph file (RON).
        graph: PathBuf,
    },
    /// Serve a local web page that shows the DRR and turns it with the mouse.
    View(Box<ViewArgs>),
    /// Find the volume's pose from one or more X-rays (2D/3D registration).
    Register(Box<RegisterArgs>),
}

/// `drr register`: the volume, geometry and physics flags of `render`, the targets, and the
/// search (see register.rs).
#[derive(Args)]
pub struct RegisterArgs {
    /// Pipeline graph (RON): a render graph (the similarity node is added at its output) or one
    /// ending in `Similarity`. Default: the built-in sort-last pipeline (graphs/default.ron).
    pub graph: Option<PathBuf>,
    /// Target X-ray, bright where attenuation is high (see --intensity): PNG (8/16-bit), TIFF,
    /// PFM, NPY or single-frame DICOM. Repeat for several views: target i is compared with
    /// view i of the geometry (--num-angles / --gantry-angle-spacing) or of the scene file.
    #[arg(long = "target", value_name = "PATH", required = true)]
    pub targets: Vec<PathBuf>,
    /// Mask of a target (any --target format, the target's size): pixels of 0 are ignored by
    /// the metric (collimator edges, burnt-in text), others count with weight value / max (white:
    /// 1). Give one per target, in --target's order.
    #[arg(long = "target-mask", value_name = "PATH")]
    pub target_masks: Vec<PathBuf>,
    /// Ignore this many pixels along each edge of every target (a collimator's border); combines
    /// with --target-mask.
    #[arg(long, value_name = "PX", default_value_t = 0)]
    pub mask_border: usize,
    /// How the targets' stored values become attenuation-bright: auto (DICOM: from its tags;
    /// others: as stored), as-stored, inverted (negated), linear-transmission (-ln(v / max)).
    #[arg(long, value_enum, default_value_t = IntensityArg::Auto)]
    pub intensity: IntensityArg,
    /// The volume, geometry and physics, as for render (a scene file gives one view per
    /// target and the initial pose).
    #[command(flatten)]
    pub volume: VolumeArgs,
    /// Pose to start from "RX RY RZ TX TY TZ" (as --pose) [default: the scene's, else 0].
    #[arg(long, value_name = "\"RX RY RZ TX TY TZ\"", value_parser = parse_f6, allow_hyphen_values = true)]
    pub init_pose: Option<[f64; 6]>,
    /// The true pose, where known (a synthetic target): the result gains the mTRE, 3D and
    /// projected through each view, over 1000 points inside the body.
    #[arg(long, value_name = "\"RX RY RZ TX TY TZ\"", value_parser = parse_f6, allow_hyphen_values = true)]
    pub true_pose: Option<[f64; 6]>,
    /// Similarity: ncc, gradncc (Sobel gradients), mncc (global + 13 px patches, as DiffPose),
    /// mi (mutual information, 32 bins), nmi (normalised MI).
    #[arg(long, value_enum, default_value_t = MetricArg::Mncc)]
    pub metric: MetricArg,
    /// Stages in order, comma-separated: `cmaes` (global) or `nelder-mead` (local), each with
    /// `@F` to run on a detector F times coarser.
    #[arg(long, default_value = "cmaes@2,nelder-mead", value_parser = parse_stages)]
    pub stages: StageList,
    /// The volume pyramid: per stage of --stages, how many voxels along each axis are averaged
    /// into one (the Downsample pre-filter) before that stage marches the volume, e.g. "2,1":
    /// CMA-ES on the volume halved, Nelder-Mead on the full one [default: 1 for every stage].
    #[arg(long, value_name = "F,F,...", value_parser = parse_pyramid)]
    pub pyramid: Option<Pyramid>,
    /// Poses each stage may evaluate [default: CMA-ES 600, Nelder-Mead 400].
    #[arg(long, value_parser = parse_count)]
    pub max_evaluations: Option<usize>,
    /// CMA-ES initial step, in units of 1 degree / the arc of 1 degree at the body's radius
    /// [default: 3].
    #[arg(long, value_parser = parse_positive)]
    pub sigma: Option<f64>,
    /// CMA-ES random seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Where candidates are scored: `device` (the Similarity node, beside the render) or
    /// `host` (the f64 reference, each DRR read back).
    #[arg(long, value_enum, default_value_t = ScoreOn::Device)]
    pub score_on: ScoreOn,
    /// Write the result as JSON (pose, metric, evaluations, seconds, stages, mTRE).
    #[arg(short, long, value_name = "PATH")]
    pub output: Option<PathBuf>,
    /// Write each target with the final DRR's edges in red (PNG; several targets get a
    /// four-digit index).
    #[arg(long, value_name = "PATH")]
    pub overlay: Option<PathBuf>,
    /// Devices to render on (as for render).
    #[arg(long, value_parser = parse_devices)]
    pub devices: Option<Devices>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum IntensityArg {
    Auto,
    AsStored,
    Inverted,
    LinearTransmission,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MetricArg {
    Ncc,
    Gradncc,
    Mncc,
    Mi,
    Nmi,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ScoreOn {
    Device,
    Host,
}

/// A parsed `--stages` list: (optimizer is CMA-ES, detector factor) per stage.
#[derive(Clone, Debug)]
pub struct StageList(pub Vec<(bool, usize)>);

fn parse_stages(s: &str) -> Result<StageList, String> {
    let stages = s
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| {
            let (name, factor) = match p.split_once('@') {
                Some((n, f)) => match f.trim().parse::<usize>() {
                    Ok(f) if (1..=64).contains(&f) => (n.trim(), f),
                    _ => return Err(format!("`{p}`: the detector factor must be 1 to 64")),
                },
                None => (p, 1),
            };
            match name {
                "cmaes" => Ok((true, factor)),
                "nelder-mead" => Ok((false, factor)),
                other => Err(format!("`{other}` is no optimizer (cmaes or nelder-mead)")),
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    if stages.is_empty() {
        return Err(format!("\"{s}\" names no stage"));
    }
    Ok(StageList(stages))
}

/// A parsed `--pyramid` list: the volume factor of each stage.
#[derive(Clone, Debug)]
pub struct Pyramid(pub Vec<u32>);

fn parse_pyramid(s: &str) -> Result<Pyramid, String> {
    let max = drr::register::pyramid::MAX_VOLUME_FACTOR;
    let factors = s
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| match p.parse::<u32>() {
            Ok(f) if (1..=max).contains(&f) => Ok(f),
            _ => Err(format!("`{p}`: a volume factor is 1 to {max}")),
        })
        .collect::<Result<Vec<_>, _>>()?;
    if factors.is_empty() {
        return Err(format!("\"{s}\" names no factor"));
    }
    Ok(Pyramid(factors))
}

/// `drr view`: the volume and geometry flags of `render`, and where the page is served.
#[derive(Args)]
pub struct ViewArgs {
    /// Pipeline graph (RON). Default: the built-in sort-last pipeline (graphs/default.ron).
    pub graph: Option<PathBuf>,
    /// The volume, geometry and physics, as for render (the viewer starts from a scene file's
    /// first cone-beam view).
    #[command(flatten)]
    pub volume: VolumeArgs,
    /// Devices to start on (as for render); the page changes them.
    #[arg(long, value_parser = parse_devices)]
    pub devices: Option<Devices>,
    /// Address to listen on. Anything but a loopback address lets other machines drive the
    /// renderer and write into --save-dir.
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1")]
    pub bind: std::net::IpAddr,
    /// Port to listen on (0: a free one).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// Open the page in the default browser.
    #[arg(long)]
    pub open: bool,
    /// Folder the page's save buttons write images and scene files into.
    #[arg(long, value_name = "DIR", default_value = ".")]
    pub save_dir: PathBuf,
}

#[derive(Args)]
pub struct BenchArgs {
    /// Volume sizes: `paper` (the paper's six, 512^3 to 2048x2048x1024), or a list such as
    /// `512^3,1024x512x512`.
    #[arg(long, value_parser = parse_sizes)]
    pub sizes: Option<Sizes>,
    /// Small scenes and the smallest size only: a first look in a minute.
    #[arg(long)]
    pub quick: bool,
    /// Sections to run (default all but register and physics): throughput, accuracy, loop,
    /// peer, registration (small detectors, batches), register (registrations from random
    /// starts), physics (each physics stage against the plain DRR).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<BenchSection>,
    /// Register: trials per case [default: 100; with --quick 5].
    #[arg(long, value_parser = parse_count)]
    pub trials: Option<usize>,
    /// Register: the cases, comma-separated: phantom (thorax phantom), ct (the CT-like volume of
    /// --ct-size at a 256² detector) [default: phantom,ct; with --quick: phantom].
    #[arg(long, value_delimiter = ',', value_enum)]
    pub register_cases: Vec<crate::bench::options::RegisterCase>,
    /// Views in the sweep, evenly over 360 degrees.
    #[arg(long, default_value_t = 36, value_parser = parse_count)]
    pub angles: usize,
    /// Throughput march: trilinear step in voxels.
    #[arg(long, default_value_t = 1.0, value_parser = parse_step)]
    pub step: f32,
    /// Throughput speed mode: average F³ voxels into one before marching (1: off).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub downsample: u32,
    /// Throughput: bricks per device (several smaller 3D images instead of one).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub bricks_per_device: u64,
    /// Throughput: where the tiles are added: `auto` (on the device that made most of them, else
    /// the host) or `host` (always, as the paper).
    #[arg(long, value_enum, default_value_t = CompositeOn::Auto)]
    pub composite: CompositeOn,
    /// Poses in the embedded loop.
    #[arg(long, default_value_t = 1000, value_parser = parse_count)]
    pub poses: usize,
    /// Registration section: detector sizes, `N` (N x N) or `ROWSxCOLS`, comma separated
    /// [default: 128,200,256,512; --quick: 128,200].
    #[arg(long, value_parser = parse_detectors)]
    pub detector: Option<Detectors>,
    /// Registration section: the CT-like volume's grid "XxYxZ" [default: 512x512x133;
    /// --quick: 128x128x34].
    #[arg(long, value_name = "XxYxZ", value_parser = parse_ct_size)]
    pub ct_size: Option<[usize; 3]>,
    /// Peer section: also time `drr render` and `plastimatch drr` whole (reading, converting,
    /// building, rendering and writing 20 views) on this CT, exact and trilinear at step 1.
    #[arg(long, value_name = "PATH")]
    pub ct: Option<PathBuf>,
    /// Registration section: views a batch frame marches in one launch per brick.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=1024))]
    pub batch: u64,
    /// A device set slower than this (seconds) for the sweep renders fewer views.
    #[arg(long, default_value_t = 60.0, value_parser = parse_seconds)]
    pub max_config_seconds: f64,
    /// Devices to benchmark (as for render); default every device. Under mpirun, lists
    /// separated by ';' are per rank, as for render.
    #[arg(long, value_parser = parse_devices)]
    pub devices: Option<Devices>,
    #[cfg(feature = "mpi")]
    #[command(flatten)]
    pub mpi: MpiArgs,
    /// Also write the results as JSON.
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
    /// Write a Chrome/Perfetto trace of each device set's sweep of the last size into this
    /// folder.
    #[arg(long, value_name = "DIR")]
    pub trace_dir: Option<PathBuf>,
}

/// A parsed `--sizes` list (a newtype, so clap takes it as one value).
#[derive(Clone, Debug)]
pub struct Sizes(pub Vec<[usize; 3]>);

fn parse_sizes(s: &str) -> Result<Sizes, String> {
    crate::bench::options::parse_sizes(s).map(Sizes)
}

/// A parsed `--detector` list.
#[derive(Clone, Debug)]
pub struct Detectors(pub Vec<[usize; 2]>);

fn parse_detectors(s: &str) -> Result<Detectors, String> {
    crate::bench::options::parse_detectors(s).map(Detectors)
}

fn parse_ct_size(s: &str) -> Result<[usize; 3], String> {
    match crate::bench::options::parse_sizes(s)?[..] {
        [one] => Ok(one),
        _ => Err(format!("\"{s}\": one size")),
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum CompositeOn {
    Auto,
    Host,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchSection {
    Throughput,
    Accuracy,
    Loop,
    Peer,
    /// 2D/3D registrations from random starts (minutes; only when named).
    Register,
    Registration,
    /// Each physics stage against the plain DRR (only when named).
    Physics,
}

fn parse_step(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 100.0 => Ok(v),
        _ => Err(format!("`{s}` must be a number of voxels in (0, 100]")),
    }
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("`{s}` must be a positive number of seconds")),
    }
}

#[derive(Args)]
pub struct RenderArgs {
    /// Pipeline graph (RON). Default: the built-in sort-last pipeline (graphs/default.ron).
    pub graph: Option<PathBuf>,
    /// Output image; the format follows the extension: .png and .pgm (16-bit, windowed),
    /// .dcm (DICOM RT Image, 16-bit with rescale slope and intercept, the geometry in its tags),
    /// .tif/.tiff, .pfm, .npy, .raw (float32). Several views get a four-digit index
    /// (drr0000.png), except .npy, which stacks them in one file.
    #[arg(short, long, default_value = "drr.png")]
    pub output: PathBuf,
    #[command(flatten)]
    pub volume: VolumeArgs,
    #[command(flatten)]
    pub xray: crate::physics::XrayArgs,
    /// Write each view's geometry (source, detector, 3x4 matrix) as JSON beside the image.
    #[arg(long)]
    pub geometry_sidecar: bool,
    /// Devices to render on: indices, types (gpu, cpu, accelerator) or parts of names,
    /// comma-separated, e.g. "0,2" or "gpu,cpu" [default: the graph's placement, else all].
    /// Under mpirun, lists separated by ';' are per rank: "gpu;cpu" gives rank 0 the GPUs and
    /// rank 1 the CPUs (rank r takes list r modulo their number).
    #[arg(long, value_parser = parse_devices)]
    pub devices: Option<Devices>,
    #[cfg(feature = "mpi")]
    #[command(flatten)]
    pub mpi: MpiArgs,
    /// Print the plan before rendering.
    #[arg(long)]
    pub plan: bool,
    #[command(flatten)]
    pub profiling: ProfilingArgs,
    #[command(flatten)]
    pub image: ImageArgs,
}

/// The volume and its views, shared by render, register and view: a scene file, or a volume
/// file (or the phantom) with the geometry and physics flags.
#[derive(Args, Clone)]
pub struct VolumeArgs {
    /// A scene file (RON) giving the volume, physics, pose and views.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["geometry", "input", "phantom"])]
    pub scene: Option<PathBuf>,
    /// Input volume: NIfTI (.nii, .nii.gz), a DICOM series directory, MetaImage (.mha, .mhd) or
    /// NRRD (.nrrd, .nhdr). Default: the built-in thorax phantom.
    #[arg(short = 'I', long, value_name = "PATH", conflicts_with = "phantom")]
    pub input: Option<PathBuf>,
    /// Built-in phantom grid "X Y Z" in voxels [default: 256 256 160].
    #[arg(long, value_name = "\"X Y Z\"", value_parser = parse_dims3, allow_hyphen_values = true)]
    pub phantom: Option<[usize; 3]>,
    #[command(flatten)]
    pub geometry: GeometryArgs,
    #[command(flatten)]
    pub physics: PhysicsArgs,
}

impl RenderArgs {
    /// `render`'s arguments for `graph` and `volume` with every other flag at its default: how
    /// register and view resolve their job and graph as render would.
    pub fn of(graph: Option<PathBuf>, volume: VolumeArgs) -> RenderArgs {
        RenderArgs {
            graph,
            output: PathBuf::from("drr.png"),
            volume,
            xray: Default::default(),
            geometry_sidecar: false,
            devices: None,
            #[cfg(feature = "mpi")]
            mpi: MpiArgs {
                mpi_timeout: 60.0,
                compositing: CompositingArg::Auto,
            },
            plan: false,
            profiling: ProfilingArgs {
                trace: None,
                profile: false,
                verbose: false,
            },
            image: ImageArgs::default(),
        }
    }
}

/// Geometry, with plastimatch `drr`'s option names and meanings (see README: Geometry).
#[derive(Args, Clone)]
#[group(id = "geometry", multiple = true)]
pub struct GeometryArgs {
    /// Source to axis (isocentre) distance, mm [default: 1000].
    #[arg(long, value_parser = parse_positive, allow_hyphen_values = true)]
    pub sad: Option<f64>,
    /// Source to image (detector) distance, mm [default: 1500].
    #[arg(long, value_parser = parse_positive, allow_hyphen_values = true)]
    pub sid: Option<f64>,
    /// Detector pixels "ROWS COLS" [default: 512 512; plastimatch: 128 128].
    #[arg(long, value_name = "\"ROWS COLS\"", value_parser = parse_dims2, allow_hyphen_values = true)]
    pub dim: Option<[usize; 2]>,
    /// Detector size "ROWS COLS", mm [default: 600 600].
    #[arg(long, value_name = "\"ROWS COLS\"", value_parser = parse_size2, allow_hyphen_values = true)]
    pub detector_size: Option<[f64; 2]>,
    /// Pixel "ROW COL" the central ray hits [default: the detector centre].
    #[arg(long, value_name = "\"ROW COL\"", value_parser = parse_f2, allow_hyphen_values = true)]
    pub image_center: Option<[f64; 2]>,
    /// Isocentre "X Y Z", world (LPS) mm, or `center`: the volume's centre [default: center].
    /// plastimatch's default is the world origin: `--isocenter "0 0 0"` gives its views.
    #[arg(long, value_name = "\"X Y Z\"|center", value_parser = parse_isocenter, allow_hyphen_values = true)]
    pub isocenter: Option<Isocenter>,
    /// Detector normal "X Y Z", from the isocentre towards the source; overrides the gantry
    /// angle and gives a single view.
    #[arg(long, value_name = "\"X Y Z\"", value_parser = parse_f3, allow_hyphen_values = true)]
    pub nrm: Option<[f64; 3]>,
    /// Direction of the detector's top row "X Y Z" [default: 0 0 1].
    #[arg(long, value_name = "\"X Y Z\"", value_parser = parse_f3, allow_hyphen_values = true)]
    pub vup: Option<[f64; 3]>,
    /// Gantry angle of the first view, degrees: 0 puts the source on the patient's left (+x),
    /// 90 anterior (-y) [default: 0].
    #[arg(long, value_parser = parse_finite, allow_hyphen_values = true)]
    pub gantry_angle: Option<f64>,
    /// Number of views, at equal gantry spacing [default: 1]. GPUs march up to 16 views of a
    /// sweep in one launch; where a CPU renders, one view a frame (faster there).
    #[arg(long, value_parser = parse_count, allow_hyphen_values = true)]
    pub num_angles: Option<usize>,
    /// Gantry angle between views, degrees [default: 360 / num-angles].
    #[arg(long, value_parser = parse_finite, allow_hyphen_values = true)]
    pub gantry_angle_spacing: Option<f64>,
    /// Parallel beam: the source at infinity, rays along the central axis.
    #[arg(long)]
    pub parallel: bool,
    /// Pose of the volume "RX RY RZ TX TY TZ": rotations about world x, y, z in degrees (x
    /// first) about the volume centre, then a translation in mm.
    #[arg(long, value_name = "\"RX RY RZ TX TY TZ\"", value_parser = parse_f6, allow_hyphen_values = true)]
    pub pose: Option<[f64; 6]>,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum Algorithm {
    /// Radiological path through piecewise-constant voxels (Siddon/Jacobs).
    Exact,
    /// Trilinear samples every --step voxels.
    Trilinear,
    /// Nearest-voxel samples every --step voxels.
    Nearest,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum HuArg {
    /// mu = mu_water (1 + HU/1000), clamped at 0.
    Linear,
    /// Voxel values are attenuation in 1/mm already.
    None,
}

/// Physics and the ray model.
#[derive(Args, Clone)]
pub struct PhysicsArgs {
    /// Ray model [default: the graph's; with the built-in graph, `render` takes exact where
    /// only CPUs render (faster there, as accurate)].
    #[arg(long, value_enum)]
    pub algorithm: Option<Algorithm>,
    /// Sample spacing of the marching models (trilinear, nearest), in voxels of the smallest
    /// spacing [default: the graph's; the built-in graph: 0.5].
    #[arg(long, value_parser = parse_positive_f32, allow_hyphen_values = true)]
    pub step: Option<f32>,
    /// Output the transmitted fraction exp(-line integral) instead of the line integral.
    #[arg(long, short = 'e')]
    pub exponential: bool,
    /// How voxel values become attenuation [default: the graph's; the default graph: linear].
    #[arg(long, value_enum)]
    pub hu_conversion: Option<HuArg>,
    /// Attenuation of water, 1/mm, for --hu-conversion linear [default: 0.0194, about 70 keV].
    #[arg(long, value_parser = parse_positive_f32, allow_hyphen_values = true)]
    pub mu_water: Option<f32>,
    /// Label volume on the same grid; only voxels with --labels contribute.
    #[arg(long, value_name = "PATH", requires = "labels")]
    pub mask: Option<PathBuf>,
    /// Labels to render, e.g. 1,3,7.
    #[arg(long, value_parser = parse_labels, requires = "mask", allow_hyphen_values = true)]
    pub labels: Option<Labels>,
}

/// Rendering across MPI ranks (`mpirun -np N drr render ...`).
#[cfg(feature = "mpi")]
#[derive(Args)]
pub struct MpiArgs {
    /// Under mpirun: seconds a rank waits for another in a frame before naming it and ending
    /// the job (setup steps wait at least 600 s).
    #[arg(long, value_name = "SECS", default_value_t = 60.0, value_parser = parse_positive)]
    pub mpi_timeout: f64,
    /// Under mpirun: how partial images are summed across ranks.
    #[arg(long, value_enum, default_value_t = CompositingArg::Auto)]
    pub compositing: CompositingArg,
}

#[cfg(feature = "mpi")]
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum CompositingArg {
    /// direct-send for more than two ranks and 512 x 512 pixels or more, else gather.
    Auto,
    /// Every rank sends its partial image to rank 0, which adds them.
    Gather,
    /// One band of rows per rank: ranks add their band in parallel, then send it to rank 0.
    DirectSend,
}

/// Traces and profiles of the rendered frames.
#[derive(Args)]
pub struct ProfilingArgs {
    /// Write a Chrome/Perfetto trace of the setup (uploads, pre-filters, kernel builds) and the
    /// rendered frames (warm-up and timed) to this file.
    #[arg(long, value_name = "PATH")]
    pub trace: Option<PathBuf>,
    /// Print each node's share of every device's time in the timed frame, and in the setup.
    #[arg(long)]
    pub profile: bool,
    /// Print what the OpenCL compiler said building each kernel program (its warnings), and
    /// the process's peak host memory.
    #[arg(long, short)]
    pub verbose: bool,
}

/// The isocentre flag: a point, or the volume's centre (known once the volume is read).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Isocenter {
    Centre,
    At([f64; 3]),
}

fn parse_isocenter(s: &str) -> Result<Isocenter, String> {
    match s.trim().to_ascii_lowercase().as_str() {
        "center" | "centre" => Ok(Isocenter::Centre),
        _ => parse_f3(s)
            .map(Isocenter::At)
            .map_err(|e| format!("{e}, or `center`")),
    }
}

// ---------------------------------------------------------------------------------------------
// What is done with the rendered images (plastimatch's flags), and --strict (issue 18).

/// What becomes of the images: plastimatch `drr`'s --subwindow, --intensity-scale,
/// --autoscale and --geometry-only, and how strictly the geometry and flags are checked.
#[derive(Args, Clone, Default)]
pub struct ImageArgs {
    /// Render only detector rows R1..=R2 and columns C1..=C2 (plastimatch's order and meaning):
    /// a smaller image, pixel for pixel the same as that part of the full detector's.
    #[arg(long, value_name = "\"R1 R2 C1 C2\"", value_parser = parse_window, allow_hyphen_values = true)]
    pub subwindow: Option<[usize; 4]>,
    /// Multiply the output values by this factor (after --exponential) [default: 1].
    #[arg(long, value_name = "FACTOR", value_parser = parse_finite_f32, allow_hyphen_values = true)]
    pub intensity_scale: Option<f32>,
    /// Map each image's values linearly so its minimum and maximum become --autoscale-range.
    #[arg(long)]
    pub autoscale: bool,
    /// The range of --autoscale "MIN MAX" [default: 0 255].
    #[arg(long, value_name = "\"MIN MAX\"", value_parser = parse_range, allow_hyphen_values = true, requires = "autoscale")]
    pub autoscale_range: Option<[f32; 2]>,
    /// Write each view's geometry (JSON: source, detector, 3x4 matrix, as --geometry-sidecar
    /// names them) and render nothing.
    #[arg(long)]
    pub geometry_only: bool,
    /// Refuse what would otherwise be a warning: a view that hits nothing, a source inside the
    /// volume, a detector that cuts it or lies between source and volume, and flags that are
    /// ignored or contradict each other. (A volume only partly on the detector stays a warning.)
    #[arg(long)]
    pub strict: bool,
}

fn parse_window(s: &str) -> Result<[usize; 4], String> {
    let v: Vec<usize> = numbers(s, 4, "R1 R2 C1 C2")?;
    if v[0] > v[1] || v[2] > v[3] {
        return Err(format!(
            "\"{s}\": rows R1..=R2 and columns C1..=C2 need R1 <= R2 and C1 <= C2"
        ));
    }
    Ok([v[0], v[1], v[2], v[3]])
}

fn parse_finite_f32(s: &str) -> Result<f32, String> {
    let v = parse_finite(s)?;
    if (v as f32).is_finite() {
        Ok(v as f32)
    } else {
        Err(format!("`{s}` is out of range"))
    }
}

fn parse_range(s: &str) -> Result<[f32; 2], String> {
    let v: Vec<f32> = numbers(s, 2, "MIN MAX")?;
    if !(v[0].is_finite() && v[1].is_finite() && v[0] < v[1]) {
        return Err(format!("\"{s}\": MIN must be less than MAX, both finite"));
    }
    Ok([v[0], v[1]])
}

// Every flag that takes numbers allows values starting with `-` (`--isocenter "-10 0 5"`), so a
// negative number reaches its parser, whose message names the flag, instead of clap taking it
// for an unknown option.
fn numbers<T: std::str::FromStr>(s: &str, n: usize, what: &str) -> Result<Vec<T>, String> {
    let parts: Vec<&str> = s
        .split(|c: char| c.is_whitespace() || c == ',' || c == 'x')
        .filter(|p| !p.is_empty())
        .collect();
    if parts.len() != n {
        return Err(format!(
            "expected {n} numbers \"{what}\", got {} in \"{s}\"",
            parts.len()
        ));
    }
    parts
        .iter()
        .map(|p| {
            p.parse::<T>()
                .map_err(|_| format!("`{p}` is not a valid number in \"{s}\""))
        })
        .collect()
}

fn parse_dims2(s: &str) -> Result<[usize; 2], String> {
    let v: Vec<usize> = numbers(s, 2, "ROWS COLS")?;
    if v.contains(&0) {
        return Err(format!(
            "\"{s}\": a detector needs at least one pixel in each direction"
        ));
    }
    Ok([v[0], v[1]])
}

fn parse_dims3(s: &str) -> Result<[usize; 3], String> {
    let v: Vec<usize> = numbers(s, 3, "X Y Z")?;
    let dims = [v[0], v[1], v[2]];
    phantom::check_dims(dims)
        .map_err(|e| drr::DrrError::from(e).message_as(&format!("\"{s}\"")))?;
    Ok(dims)
}

fn finite(v: &[f64], s: &str) -> Result<(), String> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(format!("\"{s}\": values must be finite"))
    }
}

fn parse_f2(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = numbers(s, 2, "ROW COL")?;
    finite(&v, s)?;
    Ok([v[0], v[1]])
}

fn parse_f3(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = numbers(s, 3, "X Y Z")?;
    finite(&v, s)?;
    Ok([v[0], v[1], v[2]])
}

fn parse_f6(s: &str) -> Result<[f64; 6], String> {
    let v: Vec<f64> = numbers(s, 6, "RX RY RZ TX TY TZ")?;
    finite(&v, s)?;
    Ok([v[0], v[1], v[2], v[3], v[4], v[5]])
}

fn parse_finite(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a number"))?;
    finite(&[v], s)?;
    Ok(v)
}

fn parse_positive(s: &str) -> Result<f64, String> {
    let v = parse_finite(s)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(format!("`{s}` must be greater than 0"))
    }
}

fn parse_positive_f32(s: &str) -> Result<f32, String> {
    let v = parse_positive(s)?;
    if v as f32 > 0.0 && (v as f32).is_finite() {
        Ok(v as f32)
    } else {
        Err(format!("`{s}` is out of range"))
    }
}

fn parse_count(s: &str) -> Result<usize, String> {
    let v: usize = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a whole number"))?;
    if (1..=100_000).contains(&v) {
        Ok(v)
    } else {
        Err(format!("`{s}` must be between 1 and 100000"))
    }
}

/// A parsed `--devices` list (a newtype, so clap takes it as one value): one list, or one per
/// MPI rank.
#[derive(Clone, Debug)]
pub struct Devices(pub Vec<Vec<drr::engine::DeviceSelector>>);

impl Devices {
    /// The list of rank `rank` (the only one outside MPI).
    pub fn for_rank(&self, rank: usize) -> &[drr::engine::DeviceSelector] {
        &self.0[rank % self.0.len()]
    }
}

/// A parsed `--labels` list.
#[derive(Clone, Debug)]
pub struct Labels(pub Vec<i64>);

fn parse_labels(s: &str) -> Result<Labels, String> {
    drr::scene::parse_labels(s).map(Labels)
}

fn parse_devices(s: &str) -> Result<Devices, String> {
    s.split(';')
        .map(drr::render::parse_device_list)
        .collect::<Result<Vec<_>, _>>()
        .map(Devices)
}

fn parse_size2(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = numbers(s, 2, "ROWS COLS")?;
    if v.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
        return Err(format!("\"{s}\": sizes must be positive and finite"));
    }
    Ok([v[0], v[1]])
}
