//! The `drr` command line: render, devices, validate.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use clap::{Args, Parser, Subcommand};
use drr::engine::backend::sim::SimDevice;
use drr::engine::{Backend, DeviceInfo, Executor, Frame, Trace, profile};
use drr::{ConeBeam, DrrError, Renderer, output, phantom};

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
    Render(RenderArgs),
    /// List every OpenCL platform and device.
    Devices,
    /// Check a graph file and print its plan.
    Validate {
        /// Graph file (RON).
        graph: PathBuf,
    },
}

#[derive(Args)]
struct RenderArgs {
    /// Pipeline graph (RON).
    #[arg(default_value = "graphs/default.ron")]
    graph: PathBuf,
    /// Output image; the format follows the extension.
    #[arg(short, long, default_value = "drr.png")]
    output: PathBuf,
    /// Phantom grid "X Y Z" in voxels.
    #[arg(long, default_value = "256 256 160", value_parser = parse_dims3)]
    phantom: [usize; 3],
    /// Source to axis distance, mm.
    #[arg(long, default_value_t = 1000.0)]
    sad: f64,
    /// Source to image distance, mm.
    #[arg(long, default_value_t = 1500.0)]
    sid: f64,
    /// Detector pixels "ROWS COLS".
    #[arg(long, default_value = "512 512", value_parser = parse_dims2)]
    dim: [usize; 2],
    /// Detector size "ROWS COLS", mm.
    #[arg(long, default_value = "600 600", value_parser = parse_size2)]
    detector_size: [f64; 2],
    /// Gantry angle, degrees.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    gantry_angle: f64,
    /// Print the plan before rendering.
    #[arg(long)]
    plan: bool,
    #[command(flatten)]
    profiling: ProfilingArgs,
}

/// Traces and profiles of the rendered frames.
#[derive(Args)]
struct ProfilingArgs {
    /// Write a Chrome/Perfetto trace of the rendered frames (warm-up and timed) to this file.
    #[arg(long, value_name = "PATH")]
    trace: Option<PathBuf>,
    /// Print each node's share of every device's time in the timed frame.
    #[arg(long)]
    profile: bool,
}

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
    if v.contains(&0) {
        return Err(format!("\"{s}\": every size must be at least 1"));
    }
    Ok([v[0], v[1], v[2]])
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

fn render_with<B: Backend>(
    exec: &Executor<B>,
    args: &RenderArgs,
    fallback: bool,
) -> Result<(), DrrError> {
    let graph = Arc::new(drr::load_graph(&args.graph)?);
    let volume = Arc::new(phantom::thorax(args.phantom));
    let view = ConeBeam {
        sad_mm: args.sad,
        sid_mm: args.sid,
        dim: args.dim,
        detector_size_mm: args.detector_size,
        gantry_angle_deg: args.gantry_angle,
        ..ConeBeam::default()
    };
    let mut renderer = Renderer::new(exec, graph, volume.clone(), view.dim)?;
    if args.plan {
        println!("{}", renderer.plan());
    }
    let projection = view.projection();
    // One warm-up frame builds the kernels; the second is the frame time we report.
    let (_, warm_up) = renderer.render_frame(&projection)?;
    let (image, frame) = renderer.render_frame(&projection)?;
    let pitch = [0, 1].map(|k| args.detector_size[k] / args.dim[k] as f64);
    let opts = output::OutputOptions {
        pixel_pitch_mm: Some(pitch),
    };
    let what = output::write_image_with(&args.output, &image, &opts)?;
    report_frames(&args.profiling, &renderer, &warm_up, &frame)?;
    let devices: Vec<String> = renderer
        .plan()
        .devices
        .iter()
        .map(|d: &DeviceInfo| format!("{} ({})", d.label(), d.name))
        .collect();
    println!(
        "drr: {}x{} DRR of the {}x{}x{} phantom on {}{}, {} bricks, frame {:.1} ms (setup {:.0} ms) -> {} ({what})",
        image.rows,
        image.cols,
        volume.dims[0],
        volume.dims[1],
        volume.dims[2],
        devices.join(", "),
        if fallback {
            " [CPU reference: no OpenCL]"
        } else {
            ""
        },
        renderer.plan().parts.len(),
        frame.wall_ns as f64 / 1e6,
        renderer.session().setup_wall_ns as f64 / 1e6,
        args.output.display()
    );
    Ok(())
}

/// `--trace` and `--profile`.
fn report_frames<B: Backend>(
    opts: &ProfilingArgs,
    renderer: &Renderer<B>,
    warm_up: &Frame,
    timed: &Frame,
) -> Result<(), DrrError> {
    if let Some(path) = &opts.trace {
        let mut trace = Trace::for_session(renderer.session());
        trace.push_frame(warm_up);
        trace.push_frame(timed);
        trace.write_chrome(path).map_err(|e| DrrError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        println!(
            "drr: trace of 2 frames (0: warm-up, 1: timed) -> {} (open in ui.perfetto.dev)",
            path.display()
        );
    }
    if opts.profile {
        println!("{}", profile(renderer.plan(), &[timed.into()]));
    }
    Ok(())
}

fn render(args: &RenderArgs) -> Result<(), DrrError> {
    match drr::open_opencl(&|_| true) {
        Ok(exec) => render_with(&exec, args, false),
        Err(e) => {
            eprintln!(
                "warning: {e}\nwarning: rendering with drr's CPU reference kernels instead (slow)"
            );
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            render_with(&exec, args, true)
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Render(a) => render(a),
        Command::Devices => devices(),
        Command::Validate { graph } => validate(graph),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
