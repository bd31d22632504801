//! `drr render` in one process: renders the views on this machine's devices and writes the
//! images, sidecars and trace together.

use std::sync::Arc;

use drr::engine::backend::sim::SimDevice;
use drr::engine::trace::FrameRecords;
use drr::engine::{Backend, DeviceInfo, Executor, Frame, Trace, profile};
use drr::{DrrError, Renderer, output};

use crate::args::{ProfilingArgs, RenderArgs};
use crate::job::{Job, job_graph, max_detector, resolve};
use crate::progress::Bar;
use crate::{Failure, usage};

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
            let json = serde_json::to_vec_pretty(&p.sidecar()).map_err(|e| {
                output::OutputError::Encode {
                    path: image_path.with_extension("json"),
                    format: "geometry JSON",
                    source: Box::new(e),
                }
            })?;
            files.push((image_path.with_extension("json"), json));
        }
    }
    Ok((files, what))
}

/// Encodes and writes a render's images and sidecars: all of them or, on a failure, none.
#[cfg_attr(not(feature = "mpi"), allow(dead_code))]
pub fn write_images(
    args: &RenderArgs,
    job: &Job,
    images: &[drr::Image],
) -> Result<String, DrrError> {
    let (files, what) = encode_images(args, job, images)?;
    output::write_atomic_all(&files)?;
    Ok(what)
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
                .map_err(crate::errors::for_flags)?,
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
        let json = serde_json::to_vec(&trace.to_chrome_json()).map_err(|e| {
            output::OutputError::Encode {
                path: path.clone(),
                format: "Chrome trace JSON",
                source: Box::new(e),
            }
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
        for (d, ns) in drr::calibration::march_time_by_device(f) {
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

pub fn render(args: &RenderArgs) -> Result<(), Failure> {
    check_outputs(args)?;
    #[cfg(feature = "mpi")]
    if drr::mpi::launched() {
        return crate::mpi::render_mpi(args);
    }
    let job = resolve(args)?;
    let rendered = match drr::open_opencl(&|_| true) {
        Ok(exec) => render_with(&exec, args, job, false),
        // A mistyped DRR_FAULT is bad input, not a missing OpenCL runtime.
        Err(e @ DrrError::FaultSpec(_)) => Err(e),
        Err(e) => {
            eprintln!(
                "warning: {e}\nwarning: rendering with drr's CPU reference kernels instead (slow)"
            );
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            render_with(&exec, args, job, true)
        }
    };
    Ok(rendered?)
}
