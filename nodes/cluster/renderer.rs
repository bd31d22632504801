//! [`ClusterRenderer`]: the setup over every rank, and a frame step by step.

use std::sync::Arc;

use drr_engine::{Backend, DeviceInfo, Executor, Frame, SharedSplit, Trace};

use super::bands::{CompositeStats, Compositing};
use super::comm::{Comm, SETUP_TIMEOUT};
use super::error::ClusterError;
use super::fault::Fault;
use super::finish::Finish;
use super::layout::{
    DeviceSummary, Hello, RankInfo, bricks_region, digest, rank_graphs, shared_split,
};
use super::trace::Span;
use super::transport::Transport;
use crate::io::Region;
use crate::render::{Balancer, DrrError, DrrGraph, Image, Renderer, Setup};
use crate::vocab::{Drr, DrrNode, Policy};
use crate::volume::Volume;

/// Where the ranks get the volume.
pub enum ClusterVolume<'a> {
    /// Already in memory on every rank.
    Whole(Arc<Volume>),
    /// Read by each rank: `read(region)` returns the volume with at least `region`'s voxels
    /// (the others may be 0) and whether it read every voxel. It is first called with
    /// [`Region::EMPTY`] for the grid; a format that cannot read parts reads everything then,
    /// and that volume is used.
    Read(&'a dyn Fn(&Region) -> Result<crate::io::PartRead, DrrError>),
}

/// How a [`ClusterRenderer`] is set up.
pub struct ClusterSetup<'a> {
    /// The largest detector (rows, cols) its frames will use.
    pub max_detector: [usize; 2],
    /// This rank's devices (default: the graph's `placement`, else every device).
    pub devices: Option<&'a [DeviceInfo]>,
    pub compositing: Compositing,
    pub progress: Option<&'a dyn Fn(usize, usize)>,
    /// Keep each frame's records for [`ClusterRenderer::write_trace`].
    pub trace: bool,
    pub fault: Option<Fault>,
}

impl Default for ClusterSetup<'_> {
    fn default() -> Self {
        ClusterSetup {
            max_detector: [512, 512],
            devices: None,
            compositing: Compositing::Auto,
            progress: None,
            trace: false,
            fault: None,
        }
    }
}

/// One frame on one rank.
pub struct ClusterFrame {
    /// The finished image (rank 0 only).
    pub image: Option<Image>,
    /// This rank's partial render.
    pub local: Frame<Drr>,
    /// Where the frame's time went (rank 0 only).
    pub stats: Option<CompositeStats>,
}

/// A graph rendered by every rank of a cluster, each holding its share of the bricks.
pub struct ClusterRenderer<B: Backend, T: Transport> {
    pub(super) comm: Comm<T>,
    pub(super) renderer: Renderer<B>,
    pub(super) finish: Option<Finish<B>>,
    pub(super) balancer: Option<Balancer>,
    pub(super) compositing: Compositing,
    /// Cluster device index range of each rank.
    pub(super) device_ranges: Vec<std::ops::Range<usize>>,
    pub(super) ranks: Vec<RankInfo>,
    /// Rank 0: each rank's clock offset to rank 0's and its error bound (ns).
    pub(super) offsets: Vec<(i64, u64)>,
    pub(super) frames: u64,
    pub(super) trace: Option<Trace>,
    pub(super) spans: Vec<Span>,
    pub(super) fault: Option<Fault>,
    pub notes: Vec<String>,
}

/// A rank's own part of the setup: its renderer, rank 0's global filters, the region it read.
type LocalSetup<B> = (Renderer<B>, Option<Finish<B>>, Option<Region>);

impl<B: Backend, T: Transport> ClusterRenderer<B, T> {
    /// Every rank calls this with the same graph and detector: exchanges devices and ranks,
    /// lays the bricks out over every rank's devices, reads and uploads this rank's. Frames
    /// wait `comm.timeout` for a rank; setup steps at least [`SETUP_TIMEOUT`].
    pub fn new(
        exec: &Executor<B>,
        graph: &DrrGraph,
        volume: ClusterVolume<'_>,
        setup: ClusterSetup<'_>,
        mut comm: Comm<T>,
    ) -> Result<Self, ClusterError> {
        // Every rank has the same graph, so every rank refuses it here, before talking.
        super::layout::check_linear(graph)?;
        let t0 = std::time::Instant::now();
        let (me, n) = (comm.rank(), comm.size());
        let max_detector = setup.max_detector;
        let slow = comm.timeout.max(SETUP_TIMEOUT);

        // 1. This rank's devices and their ranks, then everyone's.
        let policy = graph.nodes().find_map(|(_, n)| match &n.node {
            DrrNode::Decompose(d) => Some(d.policy),
            _ => None,
        });
        let balances = policy.is_some_and(|p| !matches!(p, Policy::Equal | Policy::MemoryBalanced));
        let local = hello(
            exec,
            graph,
            setup.devices,
            max_detector,
            balances,
            n,
            comm.host(),
        );
        let (local, mut local_err) = match local {
            Ok(v) => (Some(v), None),
            Err(e) => (None, Some(e)),
        };
        let mine = match &local {
            Some((_, h)) => Ok(h),
            None => Err(local_err
                .as_ref()
                .map(|e| e.to_string())
                .unwrap_or_default()),
        };
        let hellos = comm.all_gather_result(mine, &mut local_err, slow, "exchanging devices")?;
        let (devices, _) =
            local.ok_or_else(|| ClusterError::Protocol("no devices and no error".into()))?;
        if let Some(r) = hellos.iter().position(|h| h.digest != hellos[0].digest) {
            return Err(ClusterError::Mismatch(format!(
                "rank {r} ({}) renders another graph or detector than rank 0; every rank must get the same arguments",
                hellos[r].host
            )));
        }
        let share = shared_split(&hellos, me, &devices, balances);
        let mut device_ranges = Vec::new();
        let mut at = 0;
        for h in &hellos {
            device_ranges.push(at..at + h.devices.len());
            at += h.devices.len();
        }

        // 2. Clocks, for traces and the compositing cost.
        let offsets = comm.clock_offsets(&|| exec.now_ns())?;

        // 3. This rank's bricks: read and upload; rank 0 also prepares the global filters.
        let graphs = rank_graphs(graph, &devices);
        let mut notes = graphs.notes.clone();
        let partial = Arc::new(graphs.partial);
        let setup_local = (|| -> Result<LocalSetup<B>, DrrError> {
            let (vol, read) = read_volume(
                volume,
                &partial,
                &devices,
                &share,
                max_detector,
                policy == Some(Policy::Dynamic),
                &mut notes,
            )?;
            let s = Setup {
                max_detector,
                devices: Some(&devices),
                progress: setup.progress,
                share: Some(share.clone()),
                ..Setup::default()
            };
            let renderer = Renderer::with(exec, partial.clone(), vol, s)?;
            let finish = if me == 0 {
                Finish::new(exec, &graphs.filters, &devices, max_detector, &mut notes)?
            } else {
                None
            };
            Ok((renderer, finish, read))
        })();
        let (setup_local, mut local_err) = match setup_local {
            Ok(v) => (Some(v), None),
            Err(e) => (None, Some(e)),
        };
        let ready = setup_local.as_ref().map(|(r, _, read)| RankInfo {
            rank: me,
            host: comm.host().to_string(),
            pid: std::process::id(),
            devices: share
                .local
                .iter()
                .zip(&share.devices)
                .filter(|(l, _)| l.is_some())
                .map(|(_, d)| d.label())
                .collect(),
            parts: r.plan().parts.iter().map(|p| p.summary.clone()).collect(),
            read: *read,
            setup_ns: t0.elapsed().as_nanos() as u64,
        });
        let msg = match &ready {
            Some(r) => Ok(r),
            None => Err(local_err
                .as_ref()
                .map(|e| e.to_string())
                .unwrap_or_default()),
        };
        let ranks = comm.all_gather_result(
            msg,
            &mut local_err,
            slow,
            "setting up (reading and uploading bricks)",
        )?;
        let (renderer, finish, _) =
            setup_local.ok_or_else(|| ClusterError::Protocol("setup failed silently".into()))?;
        let trace = setup.trace.then(|| Trace::with_setup(renderer.session()));
        Ok(ClusterRenderer {
            comm,
            renderer,
            finish,
            balancer: Balancer::of_graph(graph),
            compositing: setup.compositing,
            device_ranges,
            ranks,
            offsets,
            frames: 0,
            trace,
            spans: Vec::new(),
            fault: setup.fault,
            notes,
        })
    }

    pub fn rank(&self) -> usize {
        self.comm.rank()
    }
    pub fn size(&self) -> usize {
        self.comm.size()
    }
    /// Every rank: host, devices, bricks.
    pub fn ranks(&self) -> &[RankInfo] {
        &self.ranks
    }
    /// This rank's renderer (its bricks, plan and session).
    pub fn renderer(&self) -> &Renderer<B> {
        &self.renderer
    }
    /// The layout over every rank's devices.
    pub fn share(&self) -> &SharedSplit {
        self.renderer
            .share()
            .expect("a cluster renderer's bricks are shared")
    }
    /// How many times the Dynamic policy re-split the bricks.
    pub fn rebalances(&self) -> usize {
        self.balancer.as_ref().map_or(0, |b| b.rebalances)
    }
    /// Rank 0: each rank's clock offset to rank 0 (`rank0_ns = rank_ns + offset`) and its
    /// error bound, ns.
    pub fn clock_offsets(&self) -> &[(i64, u64)] {
        &self.offsets
    }

    /// The collectives, for the caller's own exchanges (every rank must make the same calls).
    pub fn comm(&mut self) -> &mut Comm<T> {
        &mut self.comm
    }

    /// The cluster's device index range of each rank.
    pub fn device_ranges(&self) -> &[std::ops::Range<usize>] {
        &self.device_ranges
    }

    /// Ends this renderer (its bricks freed) and hands back the collectives, for the next
    /// renderer over the same ranks (all ranks must do the same).
    pub fn into_comm(self) -> Comm<T> {
        self.comm
    }
}

/// Setup step 1: this rank's devices, measured when the policy balances load, as it tells the
/// other ranks.
fn hello<B: Backend>(
    exec: &Executor<B>,
    graph: &DrrGraph,
    devices: Option<&[DeviceInfo]>,
    max_detector: [usize; 2],
    balances: bool,
    ranks: usize,
    host: &str,
) -> Result<(Vec<DeviceInfo>, Hello), DrrError> {
    if max_detector.contains(&0) {
        return Err(crate::render::SetupError::NoPixels {
            rows: max_detector[0],
            cols: max_detector[1],
        }
        .into());
    }
    let devices = match devices {
        Some(d) => d.to_vec(),
        None => crate::render::select_devices(exec.devices(), &graph.placement.devices)?,
    };
    let rates: Vec<Option<f64>> = if balances && (ranks > 1 || devices.len() > 1) {
        crate::render::calibrate(exec, &devices)
            .into_iter()
            .map(|r| r.rays_per_s)
            .collect()
    } else {
        vec![None; devices.len()]
    };
    let summaries = devices
        .iter()
        .zip(rates)
        .map(|(d, r)| DeviceSummary::of(d, r))
        .collect();
    let hello = Hello {
        host: host.to_string(),
        pid: std::process::id(),
        digest: digest(graph, max_detector),
        devices: summaries,
    };
    Ok((devices, hello))
}

/// Setup step 3: the volume this rank's bricks are cut from, and the region it read when it
/// did not read every voxel (a format that reads parts reads only the bricks' boxes; under the
/// Dynamic policy every rank reads everything, as re-splits move bricks anywhere).
fn read_volume(
    volume: ClusterVolume<'_>,
    partial: &DrrGraph,
    devices: &[DeviceInfo],
    share: &SharedSplit,
    max_detector: [usize; 2],
    dynamic: bool,
    notes: &mut Vec<String>,
) -> Result<(Arc<Volume>, Option<Region>), DrrError> {
    let read = match volume {
        ClusterVolume::Whole(v) => return Ok((v, None)),
        ClusterVolume::Read(read) => read,
    };
    let probe = read(&Region::EMPTY)?;
    if probe.whole {
        return Ok((Arc::new(probe.volume), None));
    }
    if dynamic {
        notes.push("policy Dynamic: each rank reads the whole volume".into());
        return Ok((
            Arc::new(read(&Region::all(probe.volume.dims))?.volume),
            None,
        ));
    }
    let probe = Arc::new(probe.volume);
    let region = bricks_region(partial, devices, share, &probe, max_detector)?;
    let part = read(&region)?;
    Ok((Arc::new(part.volume), (!part.whole).then_some(region)))
}
