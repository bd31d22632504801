//! [`ClusterRenderer`]: the setup over every rank, and a frame step by step.

use std::sync::Arc;
use std::time::Duration;

use drr_engine::{Backend, DeviceInfo, Executor, Frame, SharedSplit, Trace};

use super::bands::{
    CompositeStats, Compositing, RankFrame, Rect, Status, add_rect, band, crop, nonzero_box,
};
use super::codec::{Failure, decode, encode, encode_failed, f32_bytes, f32s};
use super::comm::{Comm, SETUP_TIMEOUT};
use super::error::ClusterError;
use super::fault::{Fault, FaultKind};
use super::finish::Finish;
use super::layout::{
    DeviceSummary, Hello, RankInfo, bricks_region, digest, rank_graphs, shared_split,
};
use super::trace::Span;
use super::transport::Transport;
use crate::io::Region;
use crate::render::{Balancer, DrrError, DrrGraph, Image, Renderer, Setup};
use crate::vocab::{DrrNode, ImageKind, Policy, View};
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
    pub local: Frame,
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
        let local: Result<(Vec<DeviceInfo>, Hello), DrrError> = (|| {
            if max_detector.contains(&0) {
                return Err(DrrError::Invalid(format!(
                    "detector {max_detector:?} has no pixels"
                )));
            }
            let devices = match setup.devices {
                Some(d) => d.to_vec(),
                None => crate::render::select_devices(exec.devices(), &graph.placement.devices)?,
            };
            let rates: Vec<Option<f64>> = if balances && (n > 1 || devices.len() > 1) {
                crate::rank::calibrate(exec, &devices)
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
                host: comm.host().to_string(),
                pid: std::process::id(),
                digest: digest(graph, max_detector),
                devices: summaries,
            };
            Ok((devices, hello))
        })();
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
        let dynamic = policy == Some(Policy::Dynamic);
        let setup_local = (|| -> Result<LocalSetup<B>, DrrError> {
            let (vol, read) = match volume {
                ClusterVolume::Whole(v) => (v, None),
                ClusterVolume::Read(read) => {
                    let probe = read(&Region::EMPTY)?;
                    if probe.whole {
                        (Arc::new(probe.volume), None)
                    } else if dynamic {
                        // Re-splits move bricks anywhere: every rank needs every voxel.
                        notes.push("policy Dynamic: each rank reads the whole volume".into());
                        (
                            Arc::new(read(&Region::all(probe.volume.dims))?.volume),
                            None,
                        )
                    } else {
                        let probe = Arc::new(probe.volume);
                        let region =
                            bricks_region(&partial, &devices, &share, &probe, max_detector)?;
                        let part = read(&region)?;
                        (Arc::new(part.volume), (!part.whole).then_some(region))
                    }
                }
            };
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
        let trace = setup.trace.then(|| Trace::for_session(renderer.session()));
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

    /// Renders `view` on every rank (all call it); the image comes back on rank 0.
    pub fn render_view(&mut self, view: &View) -> Result<ClusterFrame, ClusterError> {
        let (me, n) = (self.comm.rank(), self.comm.size());
        let frame_no = self.frames;
        if let Some(f) = self.fault.filter(|f| f.rank == me && f.frame == frame_no) {
            match f.kind {
                FaultKind::Fail => {}
                FaultKind::Hang => loop {
                    std::thread::sleep(Duration::from_secs(3600));
                },
                FaultKind::Exit => std::process::exit(3),
            }
        }
        let (rows, cols) = (view.projection.rows, view.projection.cols);
        let scheme = self.compositing.resolve(n, rows * cols);
        let owners = if scheme == Compositing::DirectSend {
            n
        } else {
            1
        };
        let timeout = self.comm.timeout;
        let what = format!("compositing frame {frame_no}");

        // This rank's partial image.
        let t_start = self.now();
        let mut local_err: Option<DrrError> = None;
        let rendered = match self.fault {
            Some(f) if f.rank == me && f.frame == frame_no && f.kind == FaultKind::Fail => {
                Err(DrrError::Invalid(format!(
                    "fault injected at frame {frame_no} (DRR_MPI_FAULT)"
                )))
            }
            _ => self.renderer.render_view_frame(view),
        };
        let t_done = self.now();
        let (partial, local) = match rendered {
            Ok((i, f)) => (Some(i), Some(f)),
            Err(e) => {
                local_err = Some(e);
                (None, None)
            }
        };
        if let (Some(t), Some(f)) = (&mut self.trace, &local) {
            t.push_frame(f);
        }
        let march: Vec<Option<u64>> = {
            let times = local
                .as_ref()
                .map(crate::rank::march_time_by_device)
                .unwrap_or_default();
            self.renderer
                .plan()
                .devices
                .iter()
                .map(|d| times.iter().find(|(k, _)| *k == d.id.0).map(|t| t.1))
                .collect()
        };
        let failure = local_err.as_ref().map(|e| self.comm.failure(e.to_string()));

        // Step 1: each band's non-zero box to its owner.
        let tag = self.comm.next_tag();
        let t1 = self.now();
        let mut sends = Vec::new();
        let mut moved = 0usize;
        let mut own_box = Vec::with_capacity(owners);
        for b in 0..owners {
            let rows_b = band(b, owners, rows);
            let msg = match (&partial, &failure) {
                (Some(p), None) => {
                    let rect = nonzero_box(&p.data, cols, rows_b);
                    own_box.push(rect);
                    if b == me {
                        continue;
                    }
                    let body = f32_bytes(&crop(&p.data, cols, rect));
                    moved += body.len();
                    let header = RankFrame {
                        render_ns: t_done - t_start,
                        done_ns: t_done,
                        march_ns: march.clone(),
                        rect,
                    };
                    encode(&header, &body)
                }
                (_, Some(f)) => encode_failed(f),
                (None, None) => encode_failed(&self.comm.failure("no image")),
            };
            if b != me {
                sends.push((b, msg));
            }
        }
        let owner = me < owners;
        let from: Vec<usize> = if owner {
            (0..n).filter(|&q| q != me).collect()
        } else {
            Vec::new()
        };
        let got = self.comm.exchange(tag, sends, &from, timeout, &what)?;
        let bytes_in: usize = got.iter().map(Vec::len).sum();
        self.span("mpi: exchange", t1, moved);

        // Owners add their band in rank order.
        let t2 = self.now();
        let mut first_failure: Option<Failure> = failure.clone();
        let mut infos: Vec<RankFrame> = vec![RankFrame::default(); n];
        let mut acc: Vec<f32> = Vec::new();
        let (r0, r1) = if owner {
            band(me, owners, rows)
        } else {
            (0, 0)
        };
        if owner {
            acc = vec![0f32; (r1 - r0) * cols];
            let mut msgs = got.iter();
            for (q, info) in infos.iter_mut().enumerate() {
                if q == me {
                    *info = RankFrame {
                        render_ns: t_done - t_start,
                        done_ns: t_done,
                        march_ns: march.clone(),
                        rect: own_box.get(me).copied().unwrap_or_default(),
                    };
                    if let Some(p) = &partial {
                        let rect = own_box[me];
                        add_rect(&mut acc, cols, r0, rect, &crop(&p.data, cols, rect));
                    }
                    continue;
                }
                let m = msgs
                    .next()
                    .ok_or_else(|| ClusterError::Protocol("a message is missing".into()))?;
                match decode::<RankFrame>(m)? {
                    Ok((h, body)) => {
                        let r = h.rect;
                        let inside = r.rows == 0
                            || (r.row0 >= r0 && r.row0 + r.rows <= r1 && r.col0 + r.cols <= cols);
                        if !inside || r.rows * r.cols * 4 != body.len() {
                            return Err(ClusterError::Protocol(format!(
                                "rank {q} sent a box outside band {me}"
                            )));
                        }
                        add_rect(&mut acc, cols, r0, h.rect, &f32s(body));
                        *info = h;
                    }
                    Err(f) => {
                        if first_failure.as_ref().is_none_or(|g| f.rank < g.rank) {
                            first_failure = Some(f);
                        }
                    }
                }
            }
        }
        self.span("mpi: sum", t2, 0);

        // Step 2: the bands to rank 0.
        let tag = self.comm.next_tag();
        let t3 = self.now();
        let mut image: Option<Vec<f32>> = None;
        let mut collected_in = 0usize;
        if me == 0 {
            let from: Vec<usize> = (1..owners).collect();
            let bands = self.comm.exchange(tag, Vec::new(), &from, timeout, &what)?;
            collected_in = bands.iter().map(Vec::len).sum();
            let mut img = vec![0f32; rows * cols];
            img[r0 * cols..r1 * cols].copy_from_slice(&acc);
            for (k, m) in bands.iter().enumerate() {
                let b = k + 1;
                let (s0, s1) = band(b, owners, rows);
                match decode::<Rect>(m)? {
                    Ok((_, body)) if body.len() == (s1 - s0) * cols * 4 => {
                        img[s0 * cols..s1 * cols].copy_from_slice(&f32s(body));
                    }
                    Ok(_) => {
                        return Err(ClusterError::Protocol(format!(
                            "rank {b} sent a band of the wrong size"
                        )));
                    }
                    Err(f) => {
                        if first_failure.as_ref().is_none_or(|g| f.rank < g.rank) {
                            first_failure = Some(f);
                        }
                    }
                }
            }
            image = Some(img);
        } else if owner {
            let msg = match &first_failure {
                Some(f) => encode_failed(f),
                None => encode(
                    &Rect {
                        row0: r0,
                        col0: 0,
                        rows: r1 - r0,
                        cols,
                    },
                    &f32_bytes(&acc),
                ),
            };
            moved += msg.len();
            self.comm
                .exchange(tag, vec![(0, msg)], &[], timeout, &what)?;
        }
        self.span("mpi: collect", t3, collected_in);
        let t_sum = self.now();

        // Rank 0: the global filters, the balancer, and the word to everyone.
        let mut out_image = None;
        let mut stats = None;
        let mut filter_ns = 0;
        let mut rebalance = None;
        if me == 0 {
            if first_failure.is_none() {
                let data = image.take().unwrap_or_default();
                let t4 = self.now();
                let finished = match &mut self.finish {
                    Some(f) => f.run(rows, cols, data).map(|(i, _)| i),
                    None => Ok(Image {
                        rows,
                        cols,
                        kind: ImageKind::LineIntegral,
                        window: None,
                        data,
                    }),
                };
                filter_ns = self.now() - t4;
                if self.finish.is_some() {
                    self.span("mpi: global filter (rank 0)", t4, 0);
                }
                match finished {
                    Ok(i) => out_image = Some(i),
                    Err(e) => {
                        first_failure = Some(self.comm.failure(e.to_string()));
                        local_err = Some(e);
                    }
                }
            }
            let march_all: Vec<Option<u64>> = infos
                .iter()
                .flat_map(|i| i.march_ns.iter().copied())
                .collect();
            if first_failure.is_none() {
                if let Some(b) = &mut self.balancer {
                    let share = self.renderer.share().expect("shared");
                    let t: Vec<Option<f64>> =
                        march_all.iter().map(|t| t.map(|v| v as f64)).collect();
                    if t.len() == share.weights.len() {
                        if let Some(w) = b.observe_times(&share.weights, &t) {
                            let total: f64 = w.iter().sum();
                            rebalance = Some(w.iter().map(|x| x / total).collect::<Vec<f64>>());
                        }
                    }
                }
            }
            let latest = (0..n)
                .map(|q| infos[q].done_ns as i128 + self.offsets.get(q).map_or(0, |o| o.0) as i128)
                .max()
                .unwrap_or(0);
            stats = Some(CompositeStats {
                scheme,
                render_ns: infos.iter().map(|i| i.render_ns).collect(),
                composite_ns: (t_sum as i128 - latest).max(0) as u64,
                exchange_ns: t2 - t1,
                sum_ns: t3 - t2,
                collect_ns: t_sum - t3,
                filter_ns,
                bytes_in: bytes_in + collected_in,
                bytes_moved: 0,
                march_ns: march_all,
            });
        }
        let tag = self.comm.next_tag();
        let t5 = self.now();
        let status = if me == 0 {
            let s = Status {
                failed: first_failure.clone(),
                rebalance: rebalance.clone(),
            };
            let msg = encode(&s, &[]);
            self.comm.exchange(
                tag,
                (1..n).map(|r| (r, msg.clone())).collect(),
                &[],
                timeout,
                &what,
            )?;
            s
        } else {
            // Longer than rank 0 waits for the others, so that rank 0 names a missing rank.
            let m = self
                .comm
                .exchange(tag, Vec::new(), &[0], 3 * timeout, &what)?
                .remove(0);
            match decode::<Status>(&m)? {
                Ok((s, _)) => s,
                Err(f) => Status {
                    failed: Some(f),
                    rebalance: None,
                },
            }
        };
        self.span("mpi: status", t5, 0);
        self.frames += 1;
        if let Some(f) = status.failed {
            return Err(f.error(me, &mut local_err));
        }
        if let Some(w) = status.rebalance {
            self.renderer.reshare(w)?;
        }
        if let Some(s) = &mut stats {
            s.bytes_moved = moved;
        }
        let local =
            local.ok_or_else(|| ClusterError::Protocol("a frame without a render".into()))?;
        Ok(ClusterFrame {
            image: out_image,
            local,
            stats,
        })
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
