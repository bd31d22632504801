//! `mpirun -np N drr render ...`: the render command across MPI ranks (feature `mpi`; see
//! `drr::cluster` for the design). Every rank runs this with the same arguments; rank 0
//! writes the images, the trace and the summary.

use std::cell::RefCell;
use std::time::{Duration, Instant};

use drr::cluster::{
    ClusterError, ClusterRenderer, ClusterSetup, ClusterVolume, Comm, Compositing, Fault,
    FaultKind, Transport,
};
use drr::engine::backend::sim::SimDevice;
use drr::engine::{Backend, Executor, profile};
use drr::io::{PartRead, Region};

use drr::DrrError;

use crate::args::{BenchArgs, CompositingArg, MpiArgs, RenderArgs};
use crate::bench::write_report;
use crate::job::{
    Job, cpu_only, default_model, job_graph_with, max_detector, model_of, resolve, store_int16,
};
use crate::progress::Bar;
use crate::render::{framing_warnings, plural, write_images};
use crate::{Failure, usage};

/// The test hook that makes one rank fail, hang or exit (see [`Fault::parse`]).
const FAULT_ENV: &str = "DRR_MPI_FAULT";

pub fn render_mpi(args: &RenderArgs) -> Result<(), Failure> {
    ranks(&args.mpi, |comm| run(args, comm))
}

/// `mpirun -np N drr bench`: throughput across the ranks (`crate::bench::cluster::run_cluster`).
pub fn bench_mpi(
    args: &BenchArgs,
    opts: &crate::bench::options::BenchOptions,
) -> Result<(), Failure> {
    ranks(&args.mpi, |comm| match drr::open_opencl(&|_| true) {
        Ok(exec) => bench_on(&exec, args, opts, comm),
        Err(e) => {
            say(&format!(
                "warning: drr rank {}: {e}; benchmarking drr's CPU reference kernels (slow)",
                comm.rank()
            ));
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            bench_on(&exec, args, opts, comm)
        }
    })
}

fn bench_on<B: Backend, T: Transport>(
    exec: &Executor<B>,
    args: &BenchArgs,
    opts: &crate::bench::options::BenchOptions,
    mut comm: Comm<T>,
) -> Result<(), ClusterError> {
    let devices = match &args.devices {
        Some(sel) => drr::render::select_devices(exec.devices(), sel.for_rank(comm.rank())),
        None => Ok(exec.devices().to_vec()),
    };
    let devices = comm.agree(devices, "choosing devices")?;
    let mut print = |line: &str| println!("{line}");
    let report = crate::bench::cluster::run_cluster(
        exec,
        &devices,
        opts,
        compositing(&args.mpi),
        comm,
        &mut print,
    )?;
    if let (Some(report), Some(path)) = (report, &args.json) {
        write_report(path, &report)?;
    }
    Ok(())
}

fn compositing(args: &MpiArgs) -> Compositing {
    match args.compositing {
        CompositingArg::Auto => Compositing::Auto,
        CompositingArg::Gather => Compositing::Gather,
        CompositingArg::DirectSend => Compositing::DirectSend,
    }
}

/// Runs `body` as this MPI rank; a failure is reported by every rank, a missing rank ends the
/// job.
fn ranks(
    args: &MpiArgs,
    body: impl FnOnce(Comm<drr::mpi::MpiTransport>) -> Result<(), ClusterError>,
) -> Result<(), Failure> {
    let (universe, transport) = drr::mpi::init()?;
    let (rank, size) = (transport.rank(), transport.size());
    let comm = Comm::new(transport, Duration::from_secs_f64(args.mpi_timeout));
    let result = body(comm);
    match result {
        Ok(()) => {
            drop(universe);
            Ok(())
        }
        Err(ClusterError::Injected { kind, .. }) => act_out(kind),
        Err(e) => {
            say(&format!("error: drr rank {rank} of {size}: {e}"));
            if e.is_timeout() {
                // The missing rank would keep the others waiting in MPI_Finalize.
                say(&format!(
                    "error: drr rank {rank} of {size}: ending the MPI job"
                ));
                drr::mpi::abort(3);
            }
            // Every rank reports the failure at the same step: let all of them say so before
            // the first exit ends the job.
            drr::mpi::barrier(Duration::from_secs(10));
            drop(universe);
            Err(Failure::Ranks(e))
        }
    }
}

/// Acts out the test hook's fault ([`FAULT_ENV`]) that the cluster renderer handed back: this
/// rank stops answering, or exits at once without a word (and without `MPI_Finalize`, which
/// would wait for the others), as a rank that dies would.
fn act_out(kind: FaultKind) -> ! {
    match kind {
        FaultKind::Exit => std::process::exit(3),
        FaultKind::Hang | FaultKind::Fail => loop {
            std::thread::sleep(Duration::from_secs(3600));
        },
    }
}

/// One line on stderr in one write, so lines of several ranks do not interleave.
fn say(line: &str) {
    use std::io::Write;
    let _ = std::io::stderr().write_all(format!("{line}\n").as_bytes());
}

fn run<T: Transport>(args: &RenderArgs, mut comm: Comm<T>) -> Result<(), ClusterError> {
    let job = comm.agree(
        resolve(args).and_then(|job| {
            crate::render::flag_warnings(&job, args.image.strict)?;
            Ok(job)
        }),
        "reading the arguments",
    )?;
    if comm.rank() == 0 {
        for w in &job.flag_warnings {
            say(&format!("warning: {w}"));
        }
    }
    let opened = drr::open_opencl(&|_| true);
    let fallback = opened.is_err();
    match opened {
        Ok(exec) => render_cluster(&exec, args, job, fallback, comm),
        Err(e) => {
            say(&format!(
                "warning: drr rank {}: {e}; rendering with drr's CPU reference kernels (slow)",
                comm.rank()
            ));
            let exec = drr::open_simulated(vec![SimDevice::cpu("CPU reference")]);
            render_cluster(&exec, args, job, fallback, comm)
        }
    }
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

fn median(mut v: Vec<u64>) -> u64 {
    v.sort_unstable();
    v.get(v.len() / 2).copied().unwrap_or(0)
}

fn render_cluster<B: Backend, T: Transport>(
    exec: &Executor<B>,
    args: &RenderArgs,
    mut job: Job,
    fallback: bool,
    mut comm: Comm<T>,
) -> Result<(), ClusterError> {
    let (rank, size) = (comm.rank(), comm.size());
    let mut notes = Vec::new();
    let chosen = (|| {
        let devices = match &args.devices {
            Some(sel) => Some(drr::render::select_devices(
                exec.devices(),
                sel.for_rank(rank),
            )?),
            None => None,
        };
        let fault = match std::env::var(FAULT_ENV) {
            Ok(s) if !s.is_empty() => {
                Some(Fault::parse(&s).map_err(|e| usage(format!("{FAULT_ENV}: {e}")))?)
            }
            _ => None,
        };
        Ok((devices, fault))
    })();
    let (devices, fault) = comm.agree(chosen, "choosing devices")?;
    // The default ray model must be the same on every rank (the tiles are summed): exact
    // only where every rank renders on CPUs alone.
    let mine = cpu_only(devices.as_deref().unwrap_or(exec.devices()));
    let timeout = comm.timeout;
    let all = comm.all_gather(vec![mine as u8], timeout, "choosing the ray model")?;
    let everywhere = all.iter().all(|b| b == &[1]);
    let (options, model_why) = default_model(args, &job, everywhere);
    let mut graph = comm.agree(
        job_graph_with(args, &options, &mut notes),
        "reading the graph",
    )?;
    // As in one process: the built-in graph stores int16 bricks where only CPUs render.
    if model_why.is_some() && args.xray.is_empty() && everywhere {
        store_int16(&mut graph);
    }
    if rank == 0 {
        for note in notes {
            say(&format!("note: {note}"));
        }
    }
    let bar = Bar::new();
    let quiet = drr::io::Quiet;
    let progress: &dyn drr::io::Progress = if rank == 0 { &bar } else { &quiet };
    let desc = RefCell::new(String::new());
    let read = |region: &Region| -> Result<PartRead, DrrError> {
        let (part, d) = job.load(Some(region), progress)?;
        *desc.borrow_mut() = d;
        Ok(part)
    };
    let upload = |done: usize, total: usize| {
        if done == 1 {
            progress.start("setup", total as u64);
        }
        progress.advance(done as u64);
        if done == total {
            progress.finish();
        }
    };
    let setup = ClusterSetup {
        max_detector: max_detector(&job),
        devices: devices.as_deref(),
        compositing: compositing(&args.mpi),
        progress: Some(&upload),
        trace: args.profiling.trace.is_some(),
        fault,
    };
    let mut cluster = ClusterRenderer::new(exec, &graph, ClusterVolume::Read(&read), setup, comm)?;
    if rank == 0 {
        for note in &cluster.notes {
            say(&format!("note: {note}"));
        }
    }
    if args.plan && rank == 0 {
        for r in cluster.ranks() {
            println!(
                "rank {} ({}, pid {}): {}",
                r.rank,
                r.host,
                r.pid,
                r.devices.join(", ")
            );
            for p in &r.parts {
                println!("  {p}");
            }
        }
        println!("rank 0's {}", cluster.renderer().plan());
    }
    let volume = cluster.renderer().volume().clone();
    // The same on every rank: under --strict all of them refuse the views.
    job.frame(&volume.grid());
    let framing = framing_warnings(&job, &volume.grid(), args.image.strict)?;
    if rank == 0 {
        for line in framing {
            say(&line);
        }
    }
    let pose = job.pose.world_from_volume(volume.centre_mm());
    let view = |p: &drr::Projection| drr::vocab::View {
        projection: *p,
        world_from_volume: pose,
    };
    // One warm-up frame builds the kernels; the frames after it are the ones we time.
    let projections = job.projections();
    cluster.render_view(&view(&projections[0]))?;
    let mut images = Vec::with_capacity(job.views.len());
    let mut frames = Vec::with_capacity(job.views.len());
    let mut stats = Vec::with_capacity(job.views.len());
    let mut wall = Vec::with_capacity(job.views.len());
    for p in &projections {
        let t = Instant::now();
        let f = cluster.render_view(&view(p))?;
        wall.push(t.elapsed().as_nanos() as u64);
        images.extend(f.image);
        stats.extend(f.stats);
        frames.push(f.local);
    }
    if let Some(path) = &args.profiling.trace {
        if let Some(p) = cluster.write_trace(path)? {
            println!(
                "drr: trace of {} ranks, {} frames each (0: warm-up) -> {} (open in ui.perfetto.dev)",
                size,
                frames.len() + 1,
                p.display()
            );
        }
    }
    if args.profiling.profile {
        let recs: Vec<_> = frames.iter().map(|f| f.into()).collect();
        let text = profile(cluster.renderer().plan(), &recs).to_string();
        let t = cluster.comm().timeout;
        let all = cluster
            .comm()
            .all_gather(text.into_bytes(), t, "collecting profiles")?;
        if rank == 0 {
            for (r, text) in all.iter().enumerate() {
                println!("rank {r}:\n{}", String::from_utf8_lossy(text));
            }
        }
    }
    if rank != 0 {
        return Ok(());
    }

    let what = write_images(args, &job, &mut images)?;
    let share = cluster.share().clone();
    let total_w: f64 = share.weights.iter().sum();
    let n = stats.len().max(1) as f64;
    let rank_of = |g: usize| {
        cluster
            .device_ranges()
            .iter()
            .position(|r| r.contains(&g))
            .unwrap_or(0)
    };
    let mut march = vec![0u64; share.devices.len()];
    for s in &stats {
        for (g, t) in s.march_ns.iter().enumerate() {
            if let (Some(m), Some(t)) = (march.get_mut(g), t) {
                *m += t;
            }
        }
    }
    let total_t: u64 = march.iter().sum();
    let shares: Vec<String> = share
        .devices
        .iter()
        .enumerate()
        .map(|(g, d)| {
            format!(
                "{} (rank {}) bricks {:.0}%, march {:.2} ms/frame ({:.0}% of render time)",
                d.label(),
                rank_of(g),
                100.0 * share.weights[g] / total_w,
                ms(march[g]) / n,
                100.0 * march[g] as f64 / total_t.max(1) as f64
            )
        })
        .collect();
    println!("drr: {}", shares.join("; "));
    println!(
        "drr: ray model {}{}",
        model_of(&graph),
        model_why.map_or(String::new(), |w| format!(" ({w})"))
    );
    let ranks: Vec<String> = cluster
        .ranks()
        .iter()
        .map(|r| {
            let read = match r.read {
                Some(reg) => {
                    format!(
                        ", read {:.0}% of the voxels",
                        100.0 * reg.voxels() as f64 / volume.voxel_count() as f64
                    )
                }
                None => String::new(),
            };
            format!(
                "rank {} ({}): {}, {} bricks{read}",
                r.rank,
                r.host,
                r.devices.join(", "),
                r.parts.len()
            )
        })
        .collect();
    let rebalanced = match cluster.rebalances() {
        0 => String::new(),
        k => format!(" (Dynamic: re-split {k} times; shares are the last split's)"),
    };
    println!("drr: mpi: {}{rebalanced}", ranks.join("; "));
    let scheme = stats.first().map_or(Compositing::Gather, |s| s.scheme);
    let med =
        |f: &dyn Fn(&drr::cluster::CompositeStats) -> u64| median(stats.iter().map(f).collect());
    println!(
        "drr: compositing ({scheme:?}) {:.3} ms/frame median on the critical path (last partial image ready -> sum \
         on rank 0; rank 0: exchange {:.3} ms incl. waiting, add {:.3} ms, collect {:.3} ms; {:.1} KiB in), \
         global filter {:.3} ms, slowest rank's render {:.2} ms",
        ms(med(&|s| s.composite_ns)),
        ms(med(&|s| s.exchange_ns)),
        ms(med(&|s| s.sum_ns)),
        ms(med(&|s| s.collect_ns)),
        med(&|s| s.bytes_in as u64) as f64 / 1024.0,
        ms(med(&|s| s.filter_ns)),
        ms(med(&|s| s.render_ns.iter().copied().max().unwrap_or(0))),
    );
    let setup_ms = cluster
        .ranks()
        .iter()
        .map(|r| r.setup_ns)
        .max()
        .unwrap_or(0);
    println!(
        "drr: {} of {}x{} from the {} on {size} MPI ranks ({}){}, {}, latency {:.1} ms{} \
         (setup {:.0} ms) -> {what}",
        plural(images.len(), "view"),
        images.first().map_or(0, |i| i.rows),
        images.first().map_or(0, |i| i.cols),
        desc.borrow(),
        plural(share.devices.len(), "device"),
        if fallback {
            " [CPU reference: no OpenCL]"
        } else {
            ""
        },
        plural(
            cluster.ranks().iter().map(|r| r.parts.len()).sum::<usize>(),
            "brick"
        ),
        ms(median(wall.clone())),
        if wall.len() > 1 {
            " per view (median)"
        } else {
            ""
        },
        ms(setup_ms),
    );
    Ok(())
}
