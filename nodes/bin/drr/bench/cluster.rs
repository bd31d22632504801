//! Section 1 under mpirun: throughput on every rank's devices at once.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use drr::cluster::{
    ClusterError, ClusterRenderer, ClusterSetup, ClusterVolume, Comm, Compositing, Transport,
};
use drr::engine::{Backend, DeviceInfo, Executor, profile};
use drr::geometry::Projection;
use drr::vocab::{Policy, View};
use drr::volume::Volume;
use serde::{Deserialize, Serialize};

use super::options::BenchOptions;
use super::pipeline::Pipeline;
use super::print::{print_row, size_name, throughput_header};
use super::report::{
    BenchReport, ClusterCost, NodeShare, Skipped, Stats, ThroughputRow, host_name, label,
};
use super::throughput::{
    budget_note, budget_stride, build_phantom, host_memory_short, make_trace_dir, policies, sweep,
};

/// `mpirun -np N drr bench`: every rank calls this with its own devices and the same options.
/// Throughput renders on every rank's devices at once, the layout spanning them, for each
/// policy; every rank builds the same phantom. The other sections measure one process and are
/// skipped. Rank 0 prints and gets the report.
pub fn run_cluster<B: Backend, T: Transport>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    opts: &BenchOptions,
    compositing: Compositing,
    mut comm: Comm<T>,
    out: &mut dyn FnMut(&str),
) -> Result<Option<BenchReport>, ClusterError> {
    let (me, n) = (comm.rank(), comm.size());
    let mut say = |line: &str| {
        if me == 0 {
            out(line)
        }
    };
    let slow = comm.timeout.max(drr::cluster::SETUP_TIMEOUT);
    let host = comm.host().to_string();
    let mine: Vec<(String, String)> = devices
        .iter()
        .map(|d| {
            (
                d.kind.to_string(),
                format!("({}, {}) on rank {me} ({host})", d.name, d.platform),
            )
        })
        .collect();
    let mut described = Vec::new();
    for list in gather::<Vec<(String, String)>, _, _>(&mut comm, &mine, slow, "exchanging devices")?
    {
        for (kind, d) in list {
            described.push(format!("{kind}{} {d}", described.len()));
        }
    }
    let total = described.len();
    let mut report = BenchReport::new(described, opts);
    report.host = format!("{} (rank 0 of {n} MPI ranks)", report.host);
    say(&format!(
        "drr bench, {}, on {} MPI ranks; rank 0: {}",
        report.date,
        n,
        host_name()
    ));
    for d in &report.devices {
        say(&format!("  {d}"));
    }
    for (wanted, section) in [
        (opts.accuracy, "accuracy"),
        (opts.embedded, "loop"),
        (opts.peer, "peer"),
        (opts.physics, "physics"),
    ] {
        if wanted {
            let why = format!(
                "{section}: skipped under mpirun (it measures one process on one host's devices; run `drr bench --only {section}` without mpirun)"
            );
            say(&format!("note: {why}"));
            report.not_run.push(why);
        }
    }
    if !opts.throughput {
        return Ok((me == 0).then_some(report));
    }
    if me == 0 {
        make_trace_dir(opts)?;
    }
    throughput_header(opts, &mut say);
    let views = sweep(opts.detector, opts.angles.max(1));
    for (si, &size) in opts.sizes.iter().enumerate() {
        let last = si + 1 == opts.sizes.len();
        let name = size_name(size);
        // Every rank holds the whole phantom: a size one rank cannot hold is skipped by all.
        let short = gather::<Option<String>, _, _>(
            &mut comm,
            &host_memory_short(size),
            slow,
            "checking host memory",
        )?;
        if let Some((r, why)) = short
            .iter()
            .enumerate()
            .find_map(|(r, w)| w.as_ref().map(|w| (r, w)))
        {
            let reason = format!("rank {r}: {why}");
            say(&format!("{name:<16} skipped: {reason}"));
            report.skipped.push(Skipped {
                size,
                devices: "all".into(),
                reason,
            });
            continue;
        }
        let (volume, samples) = build_phantom(size, &views[0], opts, &mut say);
        for policy in policies(total) {
            let trace = opts
                .trace_dir
                .as_ref()
                .filter(|_| last)
                .map(|d| d.join(format!("trace-{name}-{n}ranks-{policy:?}.json")));
            let (row, back) = throughput_ranks(
                exec,
                devices,
                *policy,
                &volume,
                &views,
                opts,
                compositing,
                trace.as_deref(),
                comm,
            )?;
            comm = back;
            if let Some(mut row) = row {
                row.samples_per_frame = samples;
                row.gsamples_per_s = samples * row.fps.median / 1e9;
                print_row(&row, &mut say);
                report.throughput.push(row);
            }
        }
    }
    Ok((me == 0).then_some(report))
}

/// Every rank's `mine`, in rank order.
fn gather<V: serde::de::DeserializeOwned, M: Serialize, T: Transport>(
    comm: &mut Comm<T>,
    mine: &M,
    timeout: std::time::Duration,
    what: &str,
) -> Result<Vec<V>, ClusterError> {
    let bytes = serde_json::to_vec(mine).map_err(|e| ClusterError::Protocol(e.to_string()))?;
    comm.all_gather(bytes, timeout, what)?
        .iter()
        .map(|b| {
            serde_json::from_slice(b).map_err(|e| ClusterError::Protocol(format!("{what}: {e}")))
        })
        .collect()
}

/// What a rank measured in a configuration, in the whole cluster's device labels.
#[derive(Serialize, Deserialize)]
struct RankPart {
    memory: Vec<(String, u64)>,
    nodes: Vec<NodeShare>,
    busy: Vec<(String, u64)>,
}

/// One policy over every rank's devices (all ranks call it); the row comes back on rank 0.
#[allow(clippy::too_many_arguments)]
fn throughput_ranks<B: Backend, T: Transport>(
    exec: &Executor<B>,
    devices: &[DeviceInfo],
    policy: Policy,
    volume: &Arc<Volume>,
    views: &[Projection],
    opts: &BenchOptions,
    compositing: Compositing,
    trace: Option<&Path>,
    comm: Comm<T>,
) -> Result<(Option<ThroughputRow>, Comm<T>), ClusterError> {
    let graph = Pipeline::throughput(policy, opts).graph()?;
    let t = Instant::now();
    let setup = ClusterSetup {
        max_detector: opts.detector,
        devices: Some(devices),
        compositing,
        trace: trace.is_some(),
        ..ClusterSetup::default()
    };
    let mut c = ClusterRenderer::new(
        exec,
        &graph,
        ClusterVolume::Whole(volume.clone()),
        setup,
        comm,
    )?;
    let upload_s = t.elapsed().as_secs_f64();
    let me = c.rank();
    let slow = c.comm().timeout.max(drr::cluster::SETUP_TIMEOUT);
    let t = Instant::now();
    c.render_view(&View::new(views[0]))?;
    // Rank 0's warm-up frame sets the budget for every rank.
    let stride = budget_stride(t.elapsed().as_secs_f64(), views.len(), opts);
    let stride = gather::<usize, _, _>(c.comm(), &stride, slow, "agreeing on the views")?[0];
    let chosen: Vec<&Projection> = views.iter().step_by(stride.max(1)).collect();
    let (mut times, mut frames, mut stats) = (Vec::new(), Vec::new(), Vec::new());
    for p in &chosen {
        let t = Instant::now();
        let f = c.render_view(&View::new(**p))?;
        times.push(t.elapsed().as_secs_f64());
        let mut local = f.local;
        local.output = drr::engine::HostBuf::zeroed(0);
        frames.push(local);
        stats.extend(f.stats);
    }
    if let Some(path) = trace {
        c.write_trace(path)?;
    }
    let share = c.share().clone();
    let names: std::collections::HashMap<String, String> = share
        .local
        .iter()
        .zip(&share.devices)
        .filter_map(|(l, g)| {
            Some((
                devices.iter().find(|d| Some(d.id) == *l)?.label(),
                g.label(),
            ))
        })
        .collect();
    let name = |l: &str| {
        names
            .get(l)
            .cloned()
            .unwrap_or_else(|| format!("{l} (rank {me})"))
    };
    let plan = c.renderer().plan();
    let records: Vec<_> = frames.iter().map(|f| f.into()).collect();
    let prof = profile(plan, &records);
    let part = RankPart {
        memory: plan
            .resident_by_device()
            .into_iter()
            .map(|(id, b)| (name(&plan.device(id).map_or("?".into(), |d| d.label())), b))
            .collect(),
        nodes: prof
            .rows
            .iter()
            .map(|r| NodeShare {
                device: name(&r.device),
                node: r.node.clone(),
                share: r.share,
            })
            .collect(),
        busy: prof
            .devices
            .iter()
            .filter(|d| d.placement.device().is_some())
            .map(|d| (name(&d.device), d.busy_ns))
            .collect(),
    };
    let parts = gather::<RankPart, _, _>(c.comm(), &part, slow, "collecting the results")?;
    let device_ranks: Vec<(String, usize)> = share
        .devices
        .iter()
        .enumerate()
        .map(|(g, d)| {
            (
                d.label(),
                c.device_ranges()
                    .iter()
                    .position(|r| r.contains(&g))
                    .unwrap_or(0),
            )
        })
        .collect();
    let bricks = c.ranks().iter().map(|r| r.parts.len()).sum();
    let rebalances = c.rebalances();
    let n = c.size();
    let comm = c.into_comm();
    if me != 0 {
        return Ok((None, comm));
    }
    let busy: Vec<(String, u64)> = parts.iter().flat_map(|p| p.busy.clone()).collect();
    let all_busy: f64 = busy.iter().map(|(_, b)| *b as f64).sum();
    let ms = |f: &dyn Fn(&drr::cluster::CompositeStats) -> u64| {
        Stats::of(&stats.iter().map(|s| f(s) as f64 / 1e6).collect::<Vec<_>>())
    };
    let mut note = budget_note(chosen.len(), views.len(), opts);
    if rebalances > 0 {
        note = [note, format!("re-split {rebalances} times")]
            .into_iter()
            .filter(|s| !s.is_empty())
            .collect::<Vec<_>>()
            .join("; ");
    }
    let cost = ClusterCost {
        ranks: n,
        device_ranks,
        scheme: stats
            .first()
            .map_or("?".into(), |s| format!("{:?}", s.scheme)),
        composite_ms: ms(&|s| s.composite_ns),
        exchange_ms: ms(&|s| s.exchange_ns).median,
        sum_ms: ms(&|s| s.sum_ns).median,
        collect_ms: ms(&|s| s.collect_ns).median,
        kib_in: Stats::of(
            &stats
                .iter()
                .map(|s| s.bytes_in as f64 / 1024.0)
                .collect::<Vec<_>>(),
        )
        .median,
    };
    let row = ThroughputRow {
        size: volume.dims,
        devices: label(&share.devices),
        policy: format!("{policy:?}"),
        views: chosen.len(),
        fps: Stats::of(&times.iter().map(|s| 1.0 / s).collect::<Vec<_>>()),
        frame_ms: Stats::of(&times.iter().map(|s| s * 1e3).collect::<Vec<_>>()),
        overlapped_fps: None,
        overlapped_view_fps: None,
        upload_s,
        memory_bytes: parts.iter().flat_map(|p| p.memory.clone()).collect(),
        nodes: parts.iter().flat_map(|p| p.nodes.clone()).collect(),
        device_share: busy
            .into_iter()
            .map(|(d, b)| {
                (
                    d,
                    if all_busy > 0.0 {
                        b as f64 / all_busy
                    } else {
                        0.0
                    },
                )
            })
            .collect(),
        bricks,
        samples_per_frame: 0.0,
        gsamples_per_s: 0.0,
        note,
        mpi: Some(cost),
    };
    Ok((Some(row), comm))
}
