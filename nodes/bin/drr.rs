//! The `drr` command line: render, devices, validate.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use clap::{Args, Parser, Subcommand};
use drr::engine::backend::sim::SimDevice;
use drr::engine::trace::FrameRecords;
use drr::engine::{Backend, DeviceInfo, Executor, Frame, Trace, profile};
use drr::{ConeBeam, DrrError, Renderer, output, phantom};

#[cfg(feature = "mpi")]
#[path = "drr_mpi.rs"]
mod drr_mpi;

#[derive(Parser)]
#[command(
    name = "drr",
    version,
    about = "Digitally reconstructed radiographs on every OpenCL device at once"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a DRR of the built-in thorax phantom through a pipeline graph.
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
}

#[derive(Args)]
struct BenchArgs {
    /// Volume sizes: `paper` (the paper's six, 512^3 to 2048x2048x1024), or a list such as
    /// `512^3,1024x512x512`.
    #[arg(long, value_parser = parse_sizes)]
    sizes: Option<Sizes>,
    /// Small scenes and the smallest size only: a first look in a minute.
    #[arg(long)]
    quick: bool,
    /// Sections to run (default all): throughput, accuracy, loop, peer.
    #[arg(long, value_delimiter = ',')]
    only: Vec<BenchSection>,
    /// Views in the sweep, evenly over 360 degrees.
    #[arg(long, default_value_t = 36, value_parser = parse_count)]
    angles: usize,
    /// Throughput march: trilinear step in voxels.
    #[arg(long, default_value_t = 1.0, value_parser = parse_step)]
    step: f32,
    /// Throughput speed mode: average F³ voxels into one before marching (1: off).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=16))]
    downsample: u32,
    /// Throughput: bricks per device (several smaller 3D images instead of one).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    bricks_per_device: u64,
    /// Throughput: where the tiles are added: `auto` (on the device that made most of them, else
    /// the host) or `host` (always, as the paper).
    #[arg(long, value_enum, default_value_t = CompositeOn::Auto)]
    composite: CompositeOn,
    /// Poses in the embedded loop.
    #[arg(long, default_value_t = 1000, value_parser = parse_count)]
    poses: usize,
    /// A device set slower than this (seconds) for the sweep renders fewer views.
    #[arg(long, default_value_t = 60.0, value_parser = parse_seconds)]
    max_config_seconds: f64,
    /// Devices to benchmark (as for render); default every device. Under mpirun, lists
    /// separated by ';' are per rank, as for render.
    #[arg(long, value_parser = parse_devices)]
    devices: Option<Devices>,
    #[cfg(feature = "mpi")]
    #[command(flatten)]
    mpi: MpiArgs,
    /// Also write the results as JSON.
    #[arg(long, value_name = "PATH")]
    json: Option<PathBuf>,
    /// Write a Chrome/Perfetto trace of each device set's sweep of the last size into this
    /// folder.
    #[arg(long, value_name = "DIR")]
    trace_dir: Option<PathBuf>,
}

/// A parsed `--sizes` list (a newtype, so clap takes it as one value).
#[derive(Clone, Debug)]
struct Sizes(Vec<[usize; 3]>);

fn parse_sizes(s: &str) -> Result<Sizes, String> {
    drr::bench::parse_sizes(s).map(Sizes)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum CompositeOn {
    Auto,
    Host,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum BenchSection {
    Throughput,
    Accuracy,
    Loop,
    Peer,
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
struct RenderArgs {
    /// Pipeline graph (RON). Default: the built-in sort-last pipeline (graphs/default.ron).
    graph: Option<PathBuf>,
    /// Output image; the format follows the extension: .png (16-bit, windowed), .tif/.tiff,
    /// .pfm, .npy, .raw (float32). Several views get a four-digit index (drr0000.png).
    #[arg(short, long, default_value = "drr.png")]
    output: PathBuf,
    /// A scene file (RON) giving the volume, physics, pose and views.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["geometry", "input", "phantom"])]
    scene: Option<PathBuf>,
    /// Input volume: NIfTI (.nii, .nii.gz), a DICOM series directory, MetaImage (.mha, .mhd) or
    /// NRRD (.nrrd, .nhdr). Default: the built-in thorax phantom.
    #[arg(short = 'I', long, value_name = "PATH", conflicts_with = "phantom")]
    input: Option<PathBuf>,
    /// Built-in phantom grid "X Y Z" in voxels [default: 256 256 160].
    #[arg(long, value_name = "\"X Y Z\"", value_parser = parse_dims3, allow_hyphen_values = true)]
    phantom: Option<[usize; 3]>,
    #[command(flatten)]
    geometry: GeometryArgs,
    #[command(flatten)]
    physics: PhysicsArgs,
    /// Write each view's geometry (source, detector, 3x4 matrix) as JSON beside the image.
    #[arg(long)]
    geometry_sidecar: bool,
    /// Devices to render on: indices, types (gpu, cpu, accelerator) or parts of names,
    /// comma-separated, e.g. "0,2" or "gpu,cpu" [default: the graph's placement, else all].
    /// Under mpirun, lists separated by ';' are per rank: "gpu;cpu" gives rank 0 the GPUs and
    /// rank 1 the CPUs (rank r takes list r modulo their number).
    #[arg(long, value_parser = parse_devices)]
    devices: Option<Devices>,
    #[cfg(feature = "mpi")]
    #[command(flatten)]
    mpi: MpiArgs,
    /// Print the plan before rendering.
    #[arg(long)]
    plan: bool,
    #[command(flatten)]
    profiling: ProfilingArgs,
}

/// Geometry, with plastimatch `drr`'s option names and meanings (see README: Geometry).
#[derive(Args)]
#[group(id = "geometry", multiple = true)]
struct GeometryArgs {
    /// Source to axis (isocentre) distance, mm [default: 1000].
    #[arg(long, value_parser = parse_positive, allow_hyphen_values = true)]
    sad: Option<f64>,
    /// Source to image (detector) distance, mm [default: 1500].
    #[arg(long, value_parser = parse_positive, allow_hyphen_values = true)]
    sid: Option<f64>,
    /// Detector pixels "ROWS COLS" [default: 512 512; plastimatch: 128 128].
    #[arg(long, value_name = "\"ROWS COLS\"", value_parser = parse_dims2, allow_hyphen_values = true)]
    dim: Option<[usize; 2]>,
    /// Detector size "ROWS COLS", mm [default: 600 600].
    #[arg(long, value_name = "\"ROWS COLS\"", value_parser = parse_size2, allow_hyphen_values = true)]
    detector_size: Option<[f64; 2]>,
    /// Pixel "ROW COL" the central ray hits [default: the detector centre].
    #[arg(long, value_name = "\"ROW COL\"", value_parser = parse_f2, allow_hyphen_values = true)]
    image_center: Option<[f64; 2]>,
    /// Isocentre "X Y Z", world (LPS) mm [default: 0 0 0].
    #[arg(long, value_name = "\"X Y Z\"", value_parser = parse_f3, allow_hyphen_values = true)]
    isocenter: Option<[f64; 3]>,
    /// Detector normal "X Y Z", from the isocentre towards the source; overrides the gantry
    /// angle and gives a single view.
    #[arg(long, value_name = "\"X Y Z\"", value_parser = parse_f3, allow_hyphen_values = true)]
    nrm: Option<[f64; 3]>,
    /// Direction of the detector's top row "X Y Z" [default: 0 0 1].
    #[arg(long, value_name = "\"X Y Z\"", value_parser = parse_f3, allow_hyphen_values = true)]
    vup: Option<[f64; 3]>,
    /// Gantry angle of the first view, degrees: 0 puts the source on the patient's left (+x),
    /// 90 anterior (-y) [default: 0].
    #[arg(long, value_parser = parse_finite, allow_hyphen_values = true)]
    gantry_angle: Option<f64>,
    /// Number of views, at equal gantry spacing [default: 1].
    #[arg(long, value_parser = parse_count, allow_hyphen_values = true)]
    num_angles: Option<usize>,
    /// Gantry angle between views, degrees [default: 360 / num-angles].
    #[arg(long, value_parser = parse_finite, allow_hyphen_values = true)]
    gantry_angle_spacing: Option<f64>,
    /// Parallel beam: the source at infinity, rays along the central axis.
    #[arg(long)]
    parallel: bool,
    /// Pose of the volume "RX RY RZ TX TY TZ": rotations about world x, y, z in degrees (x
    /// first) about the volume centre, then a translation in mm.
    #[arg(long, value_name = "\"RX RY RZ TX TY TZ\"", value_parser = parse_f6, allow_hyphen_values = true)]
    pose: Option<[f64; 6]>,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum Algorithm {
    /// Radiological path through piecewise-constant voxels (Siddon/Jacobs).
    Exact,
    /// Trilinear samples every --step voxels.
    Trilinear,
    /// Nearest-voxel samples every --step voxels.
    Nearest,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum HuArg {
    /// mu = mu_water (1 + HU/1000), clamped at 0.
    Linear,
    /// Voxel values are attenuation in 1/mm already.
    None,
}

/// Physics and the ray model.
#[derive(Args)]
struct PhysicsArgs {
    /// Ray model [default: the graph's].
    #[arg(long, value_enum)]
    algorithm: Option<Algorithm>,
    /// Sample spacing of the marching models, in voxels (of the smallest spacing).
    #[arg(long, value_parser = parse_positive_f32, allow_hyphen_values = true)]
    step: Option<f32>,
    /// Output the transmitted fraction exp(-line integral) instead of the line integral.
    #[arg(long, short = 'e')]
    exponential: bool,
    /// How voxel values become attenuation [default: the graph's; the default graph: linear].
    #[arg(long, value_enum)]
    hu_conversion: Option<HuArg>,
    /// Attenuation of water, 1/mm, for --hu-conversion linear [default: 0.0194, about 70 keV].
    #[arg(long, value_parser = parse_positive_f32, allow_hyphen_values = true)]
    mu_water: Option<f32>,
    /// Label volume on the same grid; only voxels with --labels contribute.
    #[arg(long, value_name = "PATH", requires = "labels")]
    mask: Option<PathBuf>,
    /// Labels to render, e.g. 1,3,7.
    #[arg(long, value_parser = parse_labels, requires = "mask", allow_hyphen_values = true)]
    labels: Option<Labels>,
}

/// Rendering across MPI ranks (`mpirun -np N drr render ...`).
#[cfg(feature = "mpi")]
#[derive(Args)]
struct MpiArgs {
    /// Under mpirun: seconds a rank waits for another in a frame before naming it and ending
    /// the job (setup steps wait at least 600 s).
    #[arg(long, value_name = "SECS", default_value_t = 60.0, value_parser = parse_positive)]
    mpi_timeout: f64,
    /// Under mpirun: how partial images are summed across ranks.
    #[arg(long, value_enum, default_value_t = CompositingArg::Auto)]
    compositing: CompositingArg,
}

#[cfg(feature = "mpi")]
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum CompositingArg {
    /// direct-send for more than two ranks and 512 x 512 pixels or more, else gather.
    Auto,
    /// Every rank sends its partial image to rank 0, which adds them.
    Gather,
    /// One band of rows per rank: ranks add their band in parallel, then send it to rank 0.
    DirectSend,
}

/// Traces and profiles of the rendered frames.
#[derive(Args)]
struct ProfilingArgs {
    /// Write a Chrome/Perfetto trace of the setup (uploads, pre-filters, kernel builds) and the
    /// rendered frames (warm-up and timed) to this file.
    #[arg(long, value_name = "PATH")]
    trace: Option<PathBuf>,
    /// Print each node's share of every device's time in the timed frame, and in the setup.
    #[arg(long)]
    profile: bool,
    /// Print what the OpenCL compiler said building each kernel program (its warnings).
    #[arg(long, short)]
    verbose: bool,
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
    phantom::check_dims(dims).map_err(|e| format!("\"{s}\": {e}"))?;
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
struct Devices(Vec<Vec<drr::engine::DeviceSelector>>);

impl Devices {
    /// The list of rank `rank` (the only one outside MPI).
    fn for_rank(&self, rank: usize) -> &[drr::engine::DeviceSelector] {
        &self.0[rank % self.0.len()]
    }
}

/// A parsed `--labels` list.
#[derive(Clone, Debug)]
struct Labels(Vec<i64>);

fn parse_labels(s: &str) -> Result<Labels, String> {
    drr::scene::parse_labels(s).map(Labels)
}

fn parse_devices(s: &str) -> Result<Devices, String> {
    s.split(';')
        .map(parse_device_list)
        .collect::<Result<Vec<_>, _>>()
        .map(Devices)
}

fn parse_device_list(s: &str) -> Result<Vec<drr::engine::DeviceSelector>, String> {
    use drr::engine::{DeviceKind, DeviceSelector};
    let v: Vec<DeviceSelector> = s
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| match p.to_ascii_lowercase().as_str() {
            "gpu" => DeviceSelector::Kind(DeviceKind::Gpu),
            "cpu" => DeviceSelector::Kind(DeviceKind::Cpu),
            "accelerator" => DeviceSelector::Kind(DeviceKind::Accelerator),
            other => other
                .parse::<usize>()
                .map_or(DeviceSelector::Name(p.to_string()), DeviceSelector::Index),
        })
        .collect();
    if v.is_empty() {
        Err(format!("\"{s}\" names no device"))
    } else {
        Ok(v)
    }
}

fn parse_size2(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = numbers(s, 2, "ROWS COLS")?;
    if v.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
        return Err(format!("\"{s}\": sizes must be positive and finite"));
    }
    Ok([v[0], v[1]])
}

fn fmt_bytes(b: u64) -> String {
    if b >= 1 << 30 {
        format!("{:.1} GiB", b as f64 / (1u64 << 30) as f64)
    } else {
        format!("{:.0} MiB", b as f64 / (1u64 << 20) as f64)
    }
}

fn devices() -> Result<(), DrrError> {
    let list =
        drr::engine::backend::opencl::probe().map_err(|e| DrrError::Devices(e.to_string()))?;
    println!(
        "{:<4} {:<6} {:<34} {:<28} {:>4} {:>6} {:>10} {:>10}  3D image max",
        "idx", "type", "device", "platform", "CUs", "MHz", "memory", "max alloc"
    );
    for d in &list {
        let img = if d.image_support {
            format!(
                "{}x{}x{}",
                d.image3d_max[0], d.image3d_max[1], d.image3d_max[2]
            )
        } else {
            "none".into()
        };
        println!(
            "{:<4} {:<6} {:<34} {:<28} {:>4} {:>6} {:>10} {:>10}  {}",
            d.id.0,
            d.kind.to_string(),
            truncate(&d.name, 34),
            truncate(&d.platform, 28),
            d.compute_units,
            d.clock_mhz,
            fmt_bytes(d.global_mem_bytes),
            fmt_bytes(d.max_alloc_bytes),
            img
        );
    }
    // Ranks: a short calibration render on each device alone.
    if let Ok(exec) = drr::open_opencl(&|_| true) {
        println!(
            "\nranks (calibration: 64x64 rays through a 64x64x40 phantom; nominal = compute units x clock x lanes):"
        );
        for r in drr::rank::calibrate(&exec, exec.devices()) {
            let measured = r.rays_per_s.map_or_else(
                || format!("failed: {}", r.note.clone().unwrap_or_default()),
                |v| format!("{v:.3e} rays/s"),
            );
            println!(
                "  {:<6} {:<34} {measured:<24} nominal {:.3e}",
                r.device.label(),
                truncate(&r.device.name, 34),
                r.nominal
            );
        }
    }
    Ok(())
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).collect::<String>() + "…"
    }
}

fn validate(path: &std::path::Path) -> Result<(), DrrError> {
    let graph = drr::load_graph(path)?;
    println!("{graph}");
    // The plan on this machine's devices, for the default phantom and detector.
    let devices = match drr::engine::backend::opencl::probe() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("note: {e}; planning on the CPU reference");
            drr::open_simulated(vec![SimDevice::cpu("CPU reference")])
                .devices()
                .to_vec()
        }
    };
    let scene = drr::vocab::Scene {
        volume: Arc::new(phantom::thorax([64, 64, 40])),
        detector: [512, 512],
    };
    let plan = drr::engine::Plan::build(&graph, &devices, &vec![1.0; devices.len()], &scene)?;
    println!("{plan}");
    println!("ok: {} is valid", path.display());
    Ok(())
}

/// Progress bars on the terminal (hidden when stderr is not one).
struct Bar(indicatif::ProgressBar);

impl Bar {
    fn new() -> Bar {
        Bar(indicatif::ProgressBar::hidden())
    }
}

impl drr::io::Progress for Bar {
    fn start(&self, what: &str, total: u64) {
        self.0
            .set_draw_target(indicatif::ProgressDrawTarget::stderr());
        self.0.set_length(total);
        self.0.set_position(0);
        self.0.set_style(
            indicatif::ProgressStyle::with_template("{msg:>12} [{bar:40}] {percent:>3}% {eta}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        self.0.set_message(what.to_string());
    }
    fn advance(&self, done: u64) {
        self.0.set_position(done);
    }
    fn finish(&self) {
        self.0.finish_and_clear();
    }
}

/// Everything `render` needs, resolved from the scene file or the flags (the volume is read
/// by [`Job::load`]).
struct Job {
    source: VolumeSource,
    /// Mask file, labels, and the value that voxels outside the labels become.
    mask: Option<(PathBuf, Vec<i64>, f32)>,
    views: Vec<drr::Projection>,
    pose: drr::geometry::Pose,
    options: drr::scene::RenderOptions,
}

enum VolumeSource {
    Phantom([usize; 3]),
    File(PathBuf),
}

impl Job {
    /// Reads the volume (and applies the mask): all of it, or with a region as much of it as
    /// the format allows reading on its own (see `drr::io::read_volume_region`); with a
    /// description for the summary.
    fn load(
        &self,
        region: Option<&drr::io::Region>,
        bar: &dyn drr::io::Progress,
    ) -> Result<(drr::io::PartRead, String), DrrError> {
        let read = |path: &std::path::Path| -> Result<drr::io::PartRead, DrrError> {
            let r = match region {
                None => drr::io::read_volume(path, bar).map(|volume| drr::io::PartRead {
                    volume,
                    whole: true,
                }),
                Some(r) => drr::io::read_volume_region(path, bar, r),
            };
            r.map_err(|e| DrrError::Invalid(e.to_string()))
        };
        let (mut part, desc) = match &self.source {
            VolumeSource::Phantom(dims) => (
                drr::io::PartRead {
                    volume: phantom::thorax(*dims),
                    whole: true,
                },
                format!("{}x{}x{} phantom", dims[0], dims[1], dims[2]),
            ),
            VolumeSource::File(path) => {
                let p = read(path)?;
                let d = p.volume.dims;
                let desc = format!("{}x{}x{} volume {}", d[0], d[1], d[2], path.display());
                (p, desc)
            }
        };
        if let Some((path, labels, air)) = &self.mask {
            let m = read(path)?;
            part.whole &= m.whole;
            part.volume = drr::scene::apply_mask(&part.volume, &m.volume, labels, *air)?;
        }
        Ok((part, desc))
    }
}

fn usage(m: impl Into<String>) -> DrrError {
    DrrError::Invalid(m.into())
}

fn resolve(args: &RenderArgs) -> Result<Job, DrrError> {
    let scene = args
        .scene
        .as_deref()
        .map(drr::scene::SceneFile::load)
        .transpose()?;
    let p = &args.physics;
    // Physics: flags win over the scene file.
    let mu_water = p.mu_water.unwrap_or(drr::scene::MU_WATER_PER_MM);
    let hu = match p.hu_conversion {
        Some(HuArg::Linear) => Some(drr::scene::HuConversion::Linear {
            mu_water_per_mm: mu_water,
        }),
        Some(HuArg::None) => Some(drr::scene::HuConversion::None),
        None if p.mu_water.is_some() => Some(drr::scene::HuConversion::Linear {
            mu_water_per_mm: mu_water,
        }),
        None => scene.as_ref().and_then(|s| s.hu_conversion),
    };
    if p.mu_water.is_some() && matches!(hu, Some(drr::scene::HuConversion::None)) {
        return Err(usage(
            "--mu-water applies to --hu-conversion linear, not none",
        ));
    }
    let options = drr::scene::RenderOptions {
        model: p.algorithm.map(|a| match a {
            Algorithm::Exact => drr::brick::Model::Exact,
            Algorithm::Trilinear => drr::brick::Model::Trilinear,
            Algorithm::Nearest => drr::brick::Model::Nearest,
        }),
        step_voxels: p.step,
        hu_conversion: hu,
        exponential: p.exponential || scene.as_ref().is_some_and(|s| s.exponential),
    };

    let source = match (&scene, &args.input) {
        (Some(s), _) => match &s.volume {
            drr::scene::VolumeSource::Phantom { dims } => VolumeSource::Phantom(*dims),
            drr::scene::VolumeSource::File(path) => VolumeSource::File(path.clone()),
        },
        (None, Some(path)) => VolumeSource::File(path.clone()),
        (None, None) => VolumeSource::Phantom(args.phantom.unwrap_or([256, 256, 160])),
    };
    let air = hu
        .unwrap_or(drr::scene::HuConversion::Linear {
            mu_water_per_mm: mu_water,
        })
        .air_value();
    let mask = match (&scene, &p.mask, &p.labels) {
        (_, Some(path), Some(labels)) => Some((path.clone(), labels.0.clone(), air)),
        (Some(s), None, None) => s
            .mask
            .as_ref()
            .map(|m| (m.path.clone(), m.labels.clone(), air)),
        _ => None,
    };

    let (views, pose) = match &scene {
        Some(s) => (
            s.views
                .iter()
                .map(|v| v.projection())
                .collect::<Result<Vec<_>, _>>()?,
            s.pose.unwrap_or_default(),
        ),
        None => {
            let g = &args.geometry;
            let base = ConeBeam {
                sad_mm: g.sad.unwrap_or(1000.0),
                sid_mm: g.sid.unwrap_or(1500.0),
                dim: g.dim.unwrap_or([512, 512]),
                detector_size_mm: g.detector_size.unwrap_or([600.0, 600.0]),
                image_center_px: g.image_center,
                isocenter_mm: g.isocenter.unwrap_or([0.0; 3]),
                gantry_angle_deg: g.gantry_angle.unwrap_or(0.0),
                nrm: g.nrm,
                vup: g.vup.unwrap_or([0.0, 0.0, 1.0]),
                parallel: g.parallel,
            };
            base.validate().map_err(|e| usage(e.to_string()))?;
            let n = if g.nrm.is_some() {
                1
            } else {
                g.num_angles.unwrap_or(1)
            };
            if g.nrm.is_some() && g.num_angles.is_some_and(|n| n > 1) {
                eprintln!(
                    "note: --nrm fixes the view, so --num-angles gives one image (as in plastimatch)"
                );
            }
            let spacing = g.gantry_angle_spacing.unwrap_or(360.0 / n as f64);
            let views = (0..n)
                .map(|i| {
                    ConeBeam {
                        gantry_angle_deg: base.gantry_angle_deg + i as f64 * spacing,
                        ..base.clone()
                    }
                    .projection()
                })
                .collect();
            let pose = g
                .pose
                .map_or_else(drr::geometry::Pose::default, |v| drr::geometry::Pose {
                    rotation_deg: [v[0], v[1], v[2]],
                    translation_mm: [v[3], v[4], v[5]],
                    centre_mm: None,
                });
            (views, pose)
        }
    };
    Ok(Job {
        source,
        mask,
        views,
        pose,
        options,
    })
}

/// The graph to render: the file's or the built-in one, with the flags' options applied.
fn job_graph(
    args: &RenderArgs,
    job: &Job,
    notes: &mut Vec<String>,
) -> Result<drr::DrrGraph, DrrError> {
    let mut graph = match &args.graph {
        Some(path) => drr::load_graph(path)?,
        None => drr::parse_graph("graphs/default.ron", drr::DEFAULT_GRAPH)?,
    };
    notes.extend(drr::scene::apply_options(&mut graph, &job.options)?);
    Ok(graph)
}

/// Writes the images (and geometry sidecars); returns what was written.
/// The image files (and geometry sidecars) of a render, encoded but not yet written.
fn encode_images(
    args: &RenderArgs,
    job: &Job,
    images: &[drr::Image],
) -> Result<(output::Files, String), DrrError> {
    let first = &job.views[0];
    let pitch = [0, 1].map(|k| {
        let step = if k == 0 {
            first.row_step_in_world
        } else {
            first.col_step_in_world
        };
        drr::geometry::norm(step)
    });
    let opts = output::OutputOptions {
        pixel_pitch_mm: Some(pitch),
    };
    let (mut files, what) = if images.len() == 1 {
        output::encode_image(&args.output, &images[0], &opts)?
    } else {
        output::encode_batch(&args.output, images, &opts)?
    };
    if args.geometry_sidecar {
        for (i, p) in job.views.iter().enumerate() {
            let image_path = if job.views.len() == 1 {
                args.output.clone()
            } else {
                output::batch_path(&args.output, i)
            };
            let json = serde_json::to_vec_pretty(&p.sidecar()).map_err(|e| usage(e.to_string()))?;
            files.push((image_path.with_extension("json"), json));
        }
    }
    Ok((files, what))
}

/// Encodes and writes a render's images and sidecars: all of them or, on a failure, none.
#[cfg_attr(not(feature = "mpi"), allow(dead_code))]
fn write_images(args: &RenderArgs, job: &Job, images: &[drr::Image]) -> Result<String, DrrError> {
    let (files, what) = encode_images(args, job, images)?;
    output::write_atomic_all(&files)?;
    Ok(what)
}

fn max_detector(job: &Job) -> [usize; 2] {
    [
        job.views.iter().map(|v| v.rows).max().unwrap_or(1),
        job.views.iter().map(|v| v.cols).max().unwrap_or(1),
    ]
}

fn render_with<B: Backend>(
    exec: &Executor<B>,
    args: &RenderArgs,
    job: Job,
    fallback: bool,
) -> Result<(), DrrError> {
    let mut notes = Vec::new();
    let graph = job_graph(args, &job, &mut notes);
    for note in notes {
        eprintln!("note: {note}");
    }
    let graph = Arc::new(graph?);
    let max_detector = max_detector(&job);
    let bar = Bar::new();
    let (part, volume_desc) = job.load(None, &bar)?;
    let volume = Arc::new(part.volume);
    let bytes = volume.voxel_count() * 4;
    let upload = |done: usize, total: usize| {
        if done == 1 {
            drr::io::Progress::start(&bar, &format!("setup {} MiB", bytes >> 20), total as u64);
        }
        drr::io::Progress::advance(&bar, done as u64);
        if done == total {
            drr::io::Progress::finish(&bar);
        }
    };
    let chosen = match &args.devices {
        Some(sel) if sel.0.len() > 1 => {
            return Err(usage(
                "--devices: per-rank lists (separated by ';') need mpirun and a drr built with --features mpi",
            ));
        }
        Some(sel) => Some(
            drr::render::select_devices(exec.devices(), sel.for_rank(0))
                .map_err(|e| usage(format!("--devices: {e}")))?,
        ),
        None => None,
    };
    let setup = drr::Setup {
        max_detector,
        progress: Some(&upload),
        devices: chosen.as_deref(),
        ..drr::Setup::default()
    };
    let mut renderer = Renderer::with(exec, graph, volume.clone(), setup)?;
    for w in renderer.take_warnings() {
        eprintln!("warning: {w}");
    }
    if args.plan {
        println!("{}", renderer.plan());
    }
    let pose = job.pose.world_from_volume(volume.centre_mm());
    let view = |p: &drr::Projection| drr::vocab::View {
        projection: *p,
        world_from_volume: pose,
    };
    // One warm-up frame builds the kernels; the frames after it are the ones we time.
    let (_, warm_up) = renderer.render_view_frame(&view(&job.views[0]))?;
    let mut images = Vec::with_capacity(job.views.len());
    let mut frames = Vec::with_capacity(job.views.len());
    // Several views: two frames in flight, the next marching while the last is finished.
    let views: Vec<drr::vocab::View> = job.views.iter().map(view).collect();
    let batch = std::time::Instant::now();
    renderer.render_views(&views, |_, image, frame| {
        images.push(image);
        frames.push(frame);
        Ok(())
    })?;
    let batch_s = batch.elapsed().as_secs_f64();
    // Devices lost or out of memory in a frame: the frames were rendered again without them.
    for w in renderer.take_warnings() {
        eprintln!("warning: {w}");
    }
    // Images, sidecars and trace are written together: all of them or, on a failure, none.
    let (mut files, what) = encode_images(args, &job, &images)?;
    if let Some(path) = &args.profiling.trace {
        let mut trace = Trace::with_setup(renderer.session());
        trace.push_frame(&warm_up);
        for f in &frames {
            trace.push_frame(f);
        }
        let json = serde_json::to_vec(&trace.to_chrome_json()).map_err(|e| DrrError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        files.push((path.clone(), json));
    }
    output::write_atomic_all(&files)?;
    report_frames(&args.profiling, &renderer, &frames);
    let devices: Vec<String> = renderer
        .plan()
        .devices
        .iter()
        .map(|d: &DeviceInfo| format!("{} ({})", d.label(), d.name))
        .collect();
    // What the ranking chose, and each device's share of the render time.
    let total_w: f64 = renderer.weights().iter().sum();
    let mut time_by_device = vec![0u64; exec.devices().len()];
    for f in &frames {
        for (d, ns) in drr::rank::march_time_by_device(f) {
            time_by_device[d] += ns;
        }
    }
    let total_t: u64 = time_by_device.iter().sum();
    let shares: Vec<String> = renderer
        .plan()
        .devices
        .iter()
        .zip(renderer.weights())
        .map(|(d, w)| {
            let t = time_by_device[d.id.0];
            format!(
                "{} bricks {:.0}%, march {:.2} ms/frame ({:.0}% of render time)",
                d.label(),
                100.0 * w / total_w,
                t as f64 / 1e6 / frames.len() as f64,
                100.0 * t as f64 / total_t.max(1) as f64
            )
        })
        .collect();
    if renderer.plan().devices.len() > 1 {
        println!("drr: {}", shares.join("; "));
    }
    let mut ms: Vec<f64> = frames.iter().map(|f| f.wall_ns as f64 / 1e6).collect();
    ms.sort_by(f64::total_cmp);
    let out = if images.len() == 1 {
        args.output.display().to_string()
    } else {
        output::batch_path(&args.output, 0).display().to_string() + ", ..."
    };
    println!(
        "drr: {} view{} of {}x{} from the {} on {}{}, {} bricks, frame {:.1} ms{}{} (setup {:.0} ms) -> {out} ({what})",
        images.len(),
        if images.len() == 1 { "" } else { "s" },
        images[0].rows,
        images[0].cols,
        volume_desc,
        devices.join(", "),
        if fallback {
            " [CPU reference: no OpenCL]"
        } else {
            ""
        },
        renderer.plan().parts.len(),
        ms[ms.len() / 2],
        if ms.len() > 1 { " median" } else { "" },
        if ms.len() > 1 {
            format!(", {:.1} views/s", images.len() as f64 / batch_s)
        } else {
            String::new()
        },
        renderer.session().setup_wall_ns as f64 / 1e6,
    );
    Ok(())
}

/// What `--trace` wrote, and `--profile`.
fn report_frames<B: Backend>(opts: &ProfilingArgs, renderer: &Renderer<B>, timed: &[Frame]) {
    if let Some(path) = &opts.trace {
        println!(
            "drr: trace of the setup and {} frames (0: warm-up) -> {} (open in ui.perfetto.dev)",
            timed.len() + 1,
            path.display()
        );
    }
    if opts.profile {
        let frames: Vec<_> = timed.iter().map(|f| f.into()).collect();
        let setup = FrameRecords::setup_of(renderer.session());
        let p = profile(renderer.plan(), &frames).with_setup(renderer.plan(), setup);
        println!("{p}");
    }
    if opts.verbose {
        for b in renderer.session().executor().backend().builds() {
            let device = renderer
                .plan()
                .device(b.device)
                .map_or_else(|| format!("device {}", b.device.0), |d| d.label());
            let ms = b.wall_ns as f64 / 1e6;
            match b.log.as_str() {
                "" => eprintln!("drr: built {} on {device} in {ms:.1} ms", b.program),
                log => eprintln!(
                    "drr: built {} on {device} in {ms:.1} ms; the compiler said:\n{log}",
                    b.program
                ),
            }
        }
    }
}

/// Output paths that cannot be written are bad input, found before anything is read or
/// rendered.
fn check_outputs(args: &RenderArgs) -> Result<(), DrrError> {
    output::check_target(&args.output).map_err(|e| usage(format!("--output: {e}")))?;
    if let Some(path) = &args.profiling.trace {
        output::check_dir(path).map_err(|e| usage(format!("--trace: {e}")))?;
    }
    Ok(())
}

fn render(args: &RenderArgs) -> Result<(), DrrError> {
    check_outputs(args)?;
    #[cfg(feature = "mpi")]
    if drr::mpi::launched() {
        return drr_mpi::render_mpi(args);
    }
    let job = resolve(args)?;
    match drr::open_opencl(&|_| true) {
        Ok(exec) => render_with(&exec, args, job, false),
        Err(e @ DrrError::Invalid(_)) => Err(e),
        Err(e) => {
            eprintln!(
                "warning: {e}\nwarning: rendering with drr's CPU reference kernels instead (slow)"
            );
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            render_with(&exec, args, job, true)
        }
    }
}

fn bench(args: &BenchArgs) -> Result<(), DrrError> {
    let wants = |s: BenchSection| args.only.is_empty() || args.only.contains(&s);
    let default = drr::bench::BenchOptions::default();
    let opts = drr::bench::BenchOptions {
        sizes: args.sizes.clone().map(|s| s.0).unwrap_or_else(|| {
            if args.quick {
                vec![[256, 256, 256]]
            } else {
                default.sizes.clone()
            }
        }),
        angles: args.angles,
        throughput: wants(BenchSection::Throughput),
        accuracy: wants(BenchSection::Accuracy),
        embedded: wants(BenchSection::Loop),
        peer: wants(BenchSection::Peer),
        quick: args.quick,
        step_voxels: args.step,
        poses: args.poses,
        max_config_s: args.max_config_seconds,
        trace_dir: args.trace_dir.clone(),
        layout: drr::bench::Layout {
            downsample: args.downsample,
            bricks_per_device: args.bricks_per_device as usize,
            composite: match args.composite {
                CompositeOn::Auto => "Auto",
                CompositeOn::Host => "Host",
            },
        },
        ..default
    };
    #[cfg(feature = "mpi")]
    if drr::mpi::launched() {
        return drr_mpi::bench_mpi(args, &opts);
    }
    let mut print = |line: &str| println!("{line}");
    let report = match drr::open_opencl(&|_| true) {
        Ok(exec) => {
            let devices = match &args.devices {
                Some(sel) if sel.0.len() > 1 => {
                    return Err(usage(
                        "--devices: per-rank lists (separated by ';') are for mpirun (a drr built with --features mpi)",
                    ));
                }
                Some(sel) => drr::render::select_devices(exec.devices(), sel.for_rank(0))?,
                None => exec.devices().to_vec(),
            };
            drr::bench::run(&exec, &devices, &opts, &mut print)?
        }
        Err(e) => {
            eprintln!("warning: {e}\nwarning: benchmarking drr's CPU reference kernels instead");
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            let devices = exec.devices().to_vec();
            drr::bench::run(&exec, &devices, &opts, &mut print)?
        }
    };
    if let Some(path) = &args.json {
        write_report(path, &report)?;
    }
    Ok(())
}

fn write_report(path: &std::path::Path, report: &drr::bench::BenchReport) -> Result<(), DrrError> {
    let text =
        serde_json::to_string_pretty(report).map_err(|e| DrrError::Invalid(e.to_string()))?;
    drr::output::write_atomic(path, text.as_bytes()).map_err(|e| DrrError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    println!("drr: results -> {}", path.display());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Render(a) => render(a),
        Command::Devices => devices(),
        Command::Bench(a) => bench(a),
        Command::Validate { graph } => validate(graph),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            // Bad input (flags, graph, scene or volume files) exits 2, as clap does for
            // malformed flags; failures while running exit 1.
            match e {
                DrrError::Graph(_) | DrrError::Invalid(_) | DrrError::Volume(_) => {
                    ExitCode::from(2)
                }
                _ => ExitCode::FAILURE,
            }
        }
    }
}
