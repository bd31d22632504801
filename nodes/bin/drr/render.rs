//! `drr render` in one process: renders the views on this machine's devices and writes the
//! images, sidecars and trace together.

use std::sync::Arc;

use drr::engine::backend::sim::SimDevice;
use drr::engine::trace::FrameRecords;
use drr::engine::{Backend, DeviceInfo, DeviceKind, Executor, Frame, Trace, profile};
use drr::vocab::Drr;
use drr::{DrrError, Renderer, output};

use crate::args::{ProfilingArgs, RenderArgs};
use crate::job::{
    Job, cpu_only, default_model, job_graph_with, max_detector, model_of, resolve, store_int16,
};
use crate::progress::{Bar, BuildNotice};
use crate::{Failure, usage};

/// Output options for the job's views as rendered: the pixel pitch and the DICOM geometry.
fn output_options(job: &Job) -> output::OutputOptions {
    let projections = job.projections();
    let first = &projections[0];
    let pitch = [first.row_step_in_world, first.col_step_in_world].map(drr::geometry::norm);
    output::OutputOptions {
        pixel_pitch_mm: Some(pitch),
        dicom: projections
            .iter()
            .zip(job.cones())
            .map(|(p, c)| output::dicom::RtImageGeometry::of_view(p, c.as_ref()))
            .collect(),
    }
}

/// Where view `i`'s geometry sidecar goes.
fn sidecar_path(args: &RenderArgs, job: &Job, i: usize) -> std::path::PathBuf {
    let image_path = if job.views.len() == 1 {
        args.output.clone()
    } else {
        output::batch_path(&args.output, i)
    };
    image_path.with_extension("json")
}

/// Each view's geometry as JSON, for `--geometry-sidecar` and `--geometry-only`.
fn sidecars(args: &RenderArgs, job: &Job) -> Result<output::Files, DrrError> {
    job.projections()
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let path = sidecar_path(args, job, i);
            let json = serde_json::to_vec_pretty(&p.sidecar()).map_err(|e| {
                output::OutputError::Encode {
                    path: path.clone(),
                    format: "geometry JSON",
                    source: Box::new(e),
                }
            })?;
            Ok((path, json))
        })
        .collect()
}

/// "a.png" for one file, "s0000.png .. s0035.png (36 files)" for several.
fn file_names(files: &[(std::path::PathBuf, Vec<u8>)]) -> String {
    match files {
        [] => String::new(),
        [one] => one.0.display().to_string(),
        [first, .., last] => format!(
            "{} .. {} ({} files)",
            first.0.display(),
            last.0.display(),
            files.len()
        ),
    }
}

/// The image files (and geometry sidecars) of a render, encoded but not yet written, with a
/// line saying what they are.
fn encode_images(
    args: &RenderArgs,
    job: &Job,
    images: &[drr::Image],
) -> Result<(output::Files, String), DrrError> {
    let opts = output_options(job);
    let (mut files, what) = if images.len() == 1 {
        output::encode_image(&args.output, &images[0], &opts)?
    } else {
        output::encode_batch(&args.output, images, &opts)?
    };
    // The images proper: a .raw's .mhd header goes with it, unnamed.
    let images_only: Vec<_> = files
        .iter()
        .filter(|(p, _)| p.extension().is_none_or(|e| e != "mhd"))
        .map(|(p, _)| (p.clone(), Vec::<u8>::new()))
        .collect();
    // A batch of files names them itself ("36 views s0000.png .. s0035.png: ...").
    let what = match images_only.as_slice() {
        [one] => format!("{}: {what}", one.0.display()),
        _ => what,
    };
    if args.geometry_sidecar {
        files.extend(sidecars(args, job)?);
    }
    Ok((files, what))
}

/// `--intensity-scale` and `--autoscale`, in plastimatch's order: scale, then map each image's
/// range onto the autoscale range.
fn postprocess(args: &RenderArgs, images: &mut [drr::Image]) {
    let im = &args.image;
    if let Some(s) = im.intensity_scale {
        for image in images.iter_mut() {
            image.data.iter_mut().for_each(|v| *v *= s);
        }
    }
    if im.autoscale {
        let [lo, hi] = im.autoscale_range.unwrap_or([0.0, 255.0]);
        for image in images.iter_mut() {
            let (min, max) = (image.min(), image.max());
            let scale = if max > min {
                (hi - lo) / (max - min)
            } else {
                0.0
            };
            image
                .data
                .iter_mut()
                .for_each(|v| *v = lo + (*v - min) * scale);
        }
    }
}

/// Encodes and writes a render's images and sidecars: all of them or, on a failure, none.
#[cfg_attr(not(feature = "mpi"), allow(dead_code))]
pub fn write_images(
    args: &RenderArgs,
    job: &Job,
    images: &mut [drr::Image],
) -> Result<String, DrrError> {
    postprocess(args, images);
    let (files, what) = encode_images(args, job, images)?;
    output::write_atomic_all(&files)?;
    Ok(what)
}

/// Under --strict, the first warning about flags as an error.
pub fn flag_warnings(job: &Job, strict: bool) -> Result<(), DrrError> {
    match job.flag_warnings.first() {
        Some(w) if strict => Err(usage(format!("{w} (--strict)"))),
        _ => Ok(()),
    }
}

/// Prints the warnings about flags; under --strict they are errors.
pub fn report_flags(job: &Job, strict: bool) -> Result<(), DrrError> {
    flag_warnings(job, strict)?;
    for w in &job.flag_warnings {
        eprintln!("warning: {w}");
    }
    Ok(())
}

/// How the views frame the volume on `grid`, one warning line each; under --strict a view that
/// hits nothing, a source inside the volume or a detector cutting it is an error instead.
pub fn framing_warnings(
    job: &Job,
    grid: &drr::volume::Grid,
    strict: bool,
) -> Result<Vec<String>, DrrError> {
    let found = job.framing(grid);
    let n = job.views.len();
    if strict {
        if let Some(f) = found.iter().find(|f| f.serious) {
            return Err(usage(format!("{} (--strict)", f.line(n))));
        }
    }
    Ok(found
        .iter()
        .map(|f| format!("warning: {}", f.line(n)))
        .collect())
}

/// Prints [`framing_warnings`].
fn report_framing(job: &Job, grid: &drr::volume::Grid, strict: bool) -> Result<(), DrrError> {
    for line in framing_warnings(job, grid, strict)? {
        eprintln!("{line}");
    }
    Ok(())
}

/// `--geometry-only`: the views' geometry as JSON, no render. The volume's header is read for
/// its centre (the default isocentre) and the framing checks.
fn geometry_only(args: &RenderArgs, mut job: Job) -> Result<(), DrrError> {
    let bar = Bar::new();
    let (part, volume_desc) = job.load(Some(&drr::io::Region::EMPTY), &bar)?;
    let grid = part.volume.grid();
    job.frame(&grid);
    report_framing(&job, &grid, args.image.strict)?;
    let files = sidecars(args, &job)?;
    output::write_atomic_all(&files)?;
    println!(
        "drr: geometry of {} of the {volume_desc}, nothing rendered -> {}",
        plural(job.views.len(), "view"),
        file_names(&files)
    );
    Ok(())
}

/// "1 view", "36 views".
pub fn plural(n: usize, what: &str) -> String {
    if n == 1 {
        format!("1 {what}")
    } else {
        format!("{n} {what}s")
    }
}

/// Milliseconds under 10 s, seconds above.
fn duration(ms: f64) -> String {
    if ms < 10_000.0 {
        format!("{ms:.1} ms")
    } else {
        format!("{:.1} s", ms / 1e3)
    }
}

fn render_with<B: Backend>(
    exec: &Executor<B>,
    args: &RenderArgs,
    mut job: Job,
    fallback: bool,
) -> Result<(), DrrError> {
    let strict = args.image.strict;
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
    let device_set = chosen.clone().unwrap_or_else(|| exec.devices().to_vec());
    let (options, model_why) = default_model(args, &job, cpu_only(&device_set));
    let mut notes = Vec::new();
    let graph = job_graph_with(args, &options, &mut notes);
    for note in notes {
        eprintln!("note: {note}");
    }
    let graph = graph?;
    let mut graph_warnings = Vec::new();
    if let (Some(step), None) = (args.volume.physics.step, args.volume.physics.algorithm) {
        if model_of(&graph) == "exact" {
            graph_warnings.push(format!(
                "--step {step} is ignored: the graph's march is exact, with no step \
                 (--algorithm trilinear samples every --step voxels)"
            ));
        }
    }
    if strict {
        if let Some(w) = graph_warnings.first() {
            return Err(usage(format!("{w} (--strict)")));
        }
    }
    for w in &graph_warnings {
        eprintln!("warning: {w}");
    }
    let mut graph = graph;
    // With the default model only: flags that name a model keep the graph's storage (as the
    // library and the Python package do).
    let cpu_int16 = model_why.is_some()
        && args.xray.is_empty()
        && cpu_only(&device_set)
        && store_int16(&mut graph);
    let model = model_of(&graph);
    let graph = Arc::new(graph);
    let max_detector = max_detector(&job);
    let bar = Bar::new();
    let (part, volume_desc) = job.load(None, &bar)?;
    let volume = Arc::new(part.volume);
    job.frame(&volume.grid());
    report_framing(&job, &volume.grid(), strict)?;
    let bytes = volume.voxel_count() * upload_bytes_per_voxel(&graph, &device_set);
    let upload = |done: usize, total: usize| {
        if done == 1 {
            drr::io::Progress::start(
                &bar,
                &format!("setup: upload {} MiB, pre-filter", bytes >> 20),
                total as u64,
            );
        }
        drr::io::Progress::advance(&bar, done as u64);
        if done == total {
            drr::io::Progress::finish(&bar);
        }
    };
    let setup = drr::Setup {
        max_detector,
        max_batch: sweep_batch(&job.projections(), &device_set),
        progress: Some(&upload),
        devices: chosen.as_deref(),
        ..drr::Setup::default()
    };
    // Builds that take longer than cached ones are announced (a cold compiler cache).
    let labels = exec.devices().iter().map(DeviceInfo::label).collect();
    let notice = BuildNotice::new(labels, bar.clone());
    exec.backend().observe_builds(Some(notice.clone()));
    let renderer = Renderer::with(exec, graph, volume.clone(), setup);
    let mut renderer = match renderer {
        Ok(r) => r,
        Err(e) => {
            exec.backend().observe_builds(None);
            return Err(e);
        }
    };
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
    let projections = job.projections();
    // One warm-up frame builds the kernels; the frames after it are the ones we time.
    let warm = renderer.render_view_frame(&view(&projections[0]));
    exec.backend().observe_builds(None);
    let (first_image, warm_up) = warm?;
    let mut images = Vec::with_capacity(projections.len());
    let mut frames = Vec::with_capacity(projections.len());
    // Several views: batches marched in one launch per brick, two frames in flight, the next
    // marching while the last is finished. The warm-up frame rendered the first view: a sweep
    // keeps its image (one view's march less); one view is rendered again, to be timed warm.
    let views: Vec<drr::vocab::View> = projections.iter().map(view).collect();
    let done = if views.len() > 1 {
        drr::io::Progress::start(
            &bar,
            &format!("rendering {} views", views.len()),
            views.len() as u64,
        );
        images.push(first_image);
        drr::io::Progress::advance(&bar, 1);
        1
    } else {
        0
    };
    let batch = std::time::Instant::now();
    let rendered = renderer.render_batches(&views[done..], |first, batch, frame| {
        let n = batch.len();
        images.extend(batch);
        frames.push(frame);
        drr::io::Progress::advance(&bar, (done + first + n) as u64);
        Ok(())
    });
    drr::io::Progress::finish(&bar);
    rendered?;
    let batch_s = batch.elapsed().as_secs_f64();
    // Devices lost or out of memory in a frame: the frames were rendered again without them.
    for w in renderer.take_warnings() {
        eprintln!("warning: {w}");
    }
    postprocess(args, &mut images);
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
                t as f64 / 1e6 / (images.len() - done).max(1) as f64,
                100.0 * t as f64 / total_t.max(1) as f64
            )
        })
        .collect();
    if renderer.plan().devices.len() > 1 {
        println!("drr: {}", shares.join("; "));
    }
    let mut ms: Vec<f64> = frames.iter().map(|f| f.wall_ns as f64 / 1e6).collect();
    ms.sort_by(f64::total_cmp);
    let bricks = renderer.plan().parts.len();
    println!(
        "drr: {} of {}x{} from the {volume_desc} on {}{}, {}",
        plural(images.len(), "view"),
        images[0].rows,
        images[0].cols,
        devices.join(", "),
        if fallback {
            " [CPU reference: no OpenCL]"
        } else {
            ""
        },
        plural(bricks, "brick"),
    );
    println!(
        "drr: ray model {model}{}{}",
        model_why.map_or(String::new(), |w| format!(" ({w})")),
        if cpu_int16 { "; voxels as int16" } else { "" }
    );
    let setup_ms = renderer.session().setup_wall_ns as f64 / 1e6;
    if images.len() > 1 {
        println!(
            "drr: latency {} per {} (median of {}, each from its start to its images); \
             throughput {:.1} views/s (two frames in flight); setup {}",
            duration(ms[ms.len() / 2]),
            if frames.len() < images.len() - done {
                format!("frame of up to {} views", renderer.max_batch())
            } else {
                "view".to_string()
            },
            ms.len(),
            (images.len() - done) as f64 / batch_s,
            duration(setup_ms),
        );
    } else {
        println!(
            "drr: latency {} for the view; setup {}",
            duration(ms[0]),
            duration(setup_ms)
        );
    }
    let compiler_said = exec
        .backend()
        .builds()
        .iter()
        .any(|b| !b.log.trim().is_empty());
    if notice.announced() > 0 && compiler_said && !args.profiling.verbose {
        eprintln!("note: -v prints what the OpenCL compiler said");
    }
    if args.profiling.verbose {
        if let Some(kib) = peak_rss_kib() {
            println!("drr: peak host memory {} MiB", kib >> 10);
        }
    }
    println!("drr: -> {what}");
    Ok(())
}

/// Bytes a voxel crosses to the devices: where only CPUs render the bricks leave the host
/// already in the march's storage (vocab/stored.rs), else as float32.
fn upload_bytes_per_voxel(graph: &drr::render::DrrGraph, devices: &[DeviceInfo]) -> usize {
    let stored = |g: drr::render::DrrGraph| {
        g.nodes().find_map(|(_, n)| match &n.node {
            drr::vocab::DrrNode::Decompose(d) => {
                d.host_conversion.as_ref().map(|c| c.storage.bytes())
            }
            _ => None,
        })
    };
    cpu_only(devices)
        .then(|| drr::vocab::convert_on_host(graph))
        .flatten()
        .and_then(stored)
        .unwrap_or(4)
}

/// Views a sweep's frame marches in one launch per brick: all of one detector size, at most
/// 16, and at most 64 MiB of tile a brick (a batch's tiles and image hold every view's). Where a
/// CPU renders, one view a frame: there a batch is slower than single views (`drr bench --only
/// registration`: 0.4-0.9x on PoCL), the caches being too small for the views to share reads.
fn sweep_batch(views: &[drr::Projection], devices: &[DeviceInfo]) -> usize {
    let size = |p: &drr::Projection| (p.rows, p.cols);
    if views.windows(2).any(|w| size(&w[0]) != size(&w[1]))
        || devices.iter().any(|d| d.kind == DeviceKind::Cpu)
    {
        return 1;
    }
    let bytes = views.first().map_or(1, |p| p.rows * p.cols * 4).max(1);
    ((64 << 20) / bytes).clamp(1, 16).min(views.len().max(1))
}

/// What `--trace` wrote, and `--profile`.
fn report_frames<B: Backend>(opts: &ProfilingArgs, renderer: &Renderer<B>, timed: &[Frame<Drr>]) {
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
    report_flags(&job, args.image.strict)?;
    if args.image.geometry_only {
        return Ok(geometry_only(args, job)?);
    }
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

/// The process's peak resident memory so far, KiB (Linux's VmHWM).
fn peak_rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}
