//! Sort-last rendering across processes: several workstations, each an MPI rank (`mpi.rs`), or
//! threads in one process for tests ([`local_group`]).
//!
//! Every rank opens and ranks its own devices; the ranks exchange a summary of them, and each
//! computes the same brick layout over all ranks' devices (the graph's policy, now across
//! hosts: a [`SharedSplit`]). A rank plans, reads and uploads only its own bricks, which stay
//! resident across frames. Each frame it renders the partial image of its bricks (its tiles
//! composited, without the global filter); the partial images are summed across ranks and rank
//! 0 runs the global filter on the sum.
//!
//! Compositing is a sum over the image's rows cut into bands, each band owned by a rank:
//! [`Compositing::DirectSend`] gives every rank a band, [`Compositing::Gather`] gives rank 0 the
//! one band. Every rank sends each owner the bounding rectangle of its non-zero pixels in the
//! owner's band; the owner adds the rectangles in rank order and sends its band to rank 0.
//! Every pixel is the sum `((0 + P0) + P1) + ...` of the ranks' partial images in rank order,
//! whatever the scheme and whatever arrives first, so results are reproducible. A rank's
//! bricks are consecutive in the layout (devices are ordered rank by rank), so with one brick
//! per rank the image equals the single-process one bit for bit; with several bricks on a rank
//! the sums are grouped differently, which changes the last bits (float addition is not
//! associative): within (k - 1) 2^-24 of the pixel for k bricks on the ray.
//!
//! Every wait has a deadline: a rank that does not answer in time is named in a
//! [`ClusterError::Timeout`], never waited for forever. A rank that fails says so in its next
//! message, and every rank reports it ([`ClusterError::Peer`]) at the same step.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use drr_engine::{
    Backend, ContextId, Describe, DescribeCtx, DeviceId, DeviceInfo, DeviceKind, Executor, Frame,
    Graph, HostBytes, MemDesc, Node, NodeError, ParamProblem, PlacementRequest, Port, RecordCtx,
    Session, SharedSplit, Stage, Trace,
};
use parking_lot::{Condvar, Mutex};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::brick::BrickPart;
use crate::io::Region;
use crate::render::{Balancer, DrrError, DrrGraph, Image, Renderer, Setup};
use crate::vocab::{
    DrrNode, GlobalFilter, IMAGE_OUT, ImageKind, ImageMeta, On, Policy, Scene, View,
};
use crate::volume::Volume;

// ---------------------------------------------------------------------------------------------
// Transport

/// A peer that did not complete its part of an exchange in time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Missing {
    pub rank: usize,
    /// We were sending to it (else receiving from it).
    pub sending: bool,
}

/// Point-to-point messages between the ranks of a group.
pub trait Transport {
    fn rank(&self) -> usize;
    fn size(&self) -> usize;
    /// This process's host, for messages.
    fn host(&self) -> String;
    /// Sends every `(to, bytes)` and receives one message from each rank of `from` (in that
    /// order), all at once so that no order of sends and receives can deadlock, by `deadline`.
    /// Messages from one rank with one tag arrive in the order sent.
    fn exchange(
        &self,
        tag: u32,
        sends: Vec<(usize, Vec<u8>)>,
        from: &[usize],
        deadline: Instant,
    ) -> Result<Vec<Vec<u8>>, Missing>;
}

/// Messages waiting, by (sender, tag), in arrival order.
type Queues = HashMap<(usize, u32), VecDeque<Vec<u8>>>;

struct Mailbox {
    queue: Mutex<Queues>,
    arrived: Condvar,
}

/// Ranks as threads of one process (tests, and the transport-independent part of the design).
pub struct LocalTransport {
    rank: usize,
    boxes: Arc<Vec<Mailbox>>,
}

/// `n` connected ranks; hand one to each thread.
pub fn local_group(n: usize) -> Vec<LocalTransport> {
    let boxes: Arc<Vec<Mailbox>> = Arc::new(
        (0..n)
            .map(|_| Mailbox {
                queue: Mutex::new(HashMap::new()),
                arrived: Condvar::new(),
            })
            .collect(),
    );
    (0..n)
        .map(|rank| LocalTransport {
            rank,
            boxes: boxes.clone(),
        })
        .collect()
}

impl Transport for LocalTransport {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.boxes.len()
    }
    fn host(&self) -> String {
        format!("thread {}", self.rank)
    }
    fn exchange(
        &self,
        tag: u32,
        sends: Vec<(usize, Vec<u8>)>,
        from: &[usize],
        deadline: Instant,
    ) -> Result<Vec<Vec<u8>>, Missing> {
        for (to, bytes) in sends {
            let b = &self.boxes[to];
            b.queue
                .lock()
                .entry((self.rank, tag))
                .or_default()
                .push_back(bytes);
            b.arrived.notify_all();
        }
        let me = &self.boxes[self.rank];
        let mut out = Vec::with_capacity(from.len());
        for &f in from {
            let mut q = me.queue.lock();
            loop {
                if let Some(m) = q.get_mut(&(f, tag)).and_then(|v| v.pop_front()) {
                    out.push(m);
                    break;
                }
                if me.arrived.wait_until(&mut q, deadline).timed_out() {
                    return Err(Missing {
                        rank: f,
                        sending: false,
                    });
                }
            }
        }
        Ok(out)
    }
}

// ---------------------------------------------------------------------------------------------
// Errors and messages

#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error(
        "rank {rank} did not answer within {secs:.0} s while {what} (it may have died or hung)"
    )]
    Timeout {
        rank: usize,
        what: String,
        secs: f64,
    },
    #[error("rank {rank} ({host}) failed: {message}")]
    Peer {
        rank: usize,
        host: String,
        message: String,
    },
    #[error(transparent)]
    Local(#[from] DrrError),
    #[error("ranks disagree: {0}")]
    Mismatch(String),
    #[error("cluster message: {0}")]
    Protocol(String),
}

impl ClusterError {
    /// A rank did not answer: the others cannot go on (under MPI: abort the job).
    pub fn is_timeout(&self) -> bool {
        matches!(self, ClusterError::Timeout { .. })
    }
}

/// Why a rank cannot go on, as it tells the others.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Failure {
    rank: usize,
    host: String,
    message: String,
}

impl Failure {
    fn error(&self, me: usize, local: &mut Option<DrrError>) -> ClusterError {
        match (self.rank == me, local.take()) {
            (true, Some(e)) => ClusterError::Local(e),
            _ => ClusterError::Peer {
                rank: self.rank,
                host: self.host.clone(),
                message: self.message.clone(),
            },
        }
    }
}

const OK: u8 = 0;
const FAILED: u8 = 1;

/// `[OK][header length u32 LE][header JSON][body]` or `[FAILED][Failure JSON]`.
fn encode<H: Serialize>(header: &H, body: &[u8]) -> Vec<u8> {
    let h = serde_json::to_vec(header).expect("headers serialise");
    let mut out = Vec::with_capacity(5 + h.len() + body.len());
    out.push(OK);
    out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(body);
    out
}

fn encode_failed(f: &Failure) -> Vec<u8> {
    let mut out = vec![FAILED];
    out.extend(serde_json::to_vec(f).expect("failures serialise"));
    out
}

/// A message: its header and body, or the failure it reports.
fn decode<H: DeserializeOwned>(bytes: &[u8]) -> Result<Result<(H, &[u8]), Failure>, ClusterError> {
    let bad = |m: String| ClusterError::Protocol(m);
    match bytes.first() {
        Some(&OK) if bytes.len() >= 5 => {
            let n = u32::from_le_bytes([bytes[1], bytes[2], bytes[3], bytes[4]]) as usize;
            let h = bytes
                .get(5..5 + n)
                .ok_or_else(|| bad("truncated header".into()))?;
            let header = serde_json::from_slice(h).map_err(|e| bad(format!("header: {e}")))?;
            Ok(Ok((header, &bytes[5 + n..])))
        }
        Some(&FAILED) => Ok(Err(
            serde_json::from_slice(&bytes[1..]).map_err(|e| bad(format!("failure: {e}")))?
        )),
        _ => Err(bad(format!("unknown message of {} bytes", bytes.len()))),
    }
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Collectives with deadlines

/// Collective operations over a [`Transport`], each with a deadline; every rank calls them in
/// the same order (each takes the next tag).
pub struct Comm<T: Transport> {
    t: T,
    pub timeout: Duration,
    tag: u32,
    host: String,
}

impl<T: Transport> Comm<T> {
    pub fn new(t: T, timeout: Duration) -> Comm<T> {
        let host = t.host();
        Comm {
            t,
            timeout,
            tag: 0,
            host,
        }
    }
    pub fn rank(&self) -> usize {
        self.t.rank()
    }
    pub fn size(&self) -> usize {
        self.t.size()
    }
    pub fn host(&self) -> &str {
        &self.host
    }
    pub fn transport(&self) -> &T {
        &self.t
    }

    fn next_tag(&mut self) -> u32 {
        // MPI guarantees tags up to 32767.
        self.tag = self.tag % 32000 + 1;
        self.tag
    }

    fn failure(&self, message: impl Into<String>) -> Failure {
        Failure {
            rank: self.rank(),
            host: self.host.clone(),
            message: message.into(),
        }
    }

    fn exchange(
        &self,
        tag: u32,
        sends: Vec<(usize, Vec<u8>)>,
        from: &[usize],
        timeout: Duration,
        what: &str,
    ) -> Result<Vec<Vec<u8>>, ClusterError> {
        self.t
            .exchange(tag, sends, from, Instant::now() + timeout)
            .map_err(|m| ClusterError::Timeout {
                rank: m.rank,
                what: what.to_string(),
                secs: timeout.as_secs_f64(),
            })
    }

    /// Every rank's bytes at every rank, in rank order (gathered at rank 0, then broadcast).
    /// Rank 0 waits `timeout` for each rank; the others wait twice as long for rank 0, so that
    /// a missing rank is named by rank 0 rather than rank 0 by everyone.
    pub fn all_gather(
        &mut self,
        mine: Vec<u8>,
        timeout: Duration,
        what: &str,
    ) -> Result<Vec<Vec<u8>>, ClusterError> {
        let (tag, me, n) = (self.next_tag(), self.rank(), self.size());
        if me == 0 {
            let others: Vec<usize> = (1..n).collect();
            let mut all = vec![mine];
            all.extend(self.exchange(tag, Vec::new(), &others, timeout, what)?);
            let mut packed = Vec::new();
            packed.extend_from_slice(&(n as u32).to_le_bytes());
            for m in &all {
                packed.extend_from_slice(&(m.len() as u64).to_le_bytes());
            }
            for m in &all {
                packed.extend_from_slice(m);
            }
            self.exchange(
                tag,
                (1..n).map(|r| (r, packed.clone())).collect(),
                &[],
                timeout,
                what,
            )?;
            Ok(all)
        } else {
            self.exchange(tag, vec![(0, mine)], &[], timeout, what)?;
            let packed = self
                .exchange(tag, Vec::new(), &[0], 2 * timeout, what)?
                .remove(0);
            unpack(&packed).ok_or_else(|| ClusterError::Protocol("a malformed all-gather".into()))
        }
    }

    /// Every rank's `Ok` value, or the first failure (by rank): every rank learns it at once.
    /// A failure of this rank comes back as `local` when given.
    fn all_gather_result<H: Serialize + DeserializeOwned>(
        &mut self,
        mine: Result<&H, String>,
        local: &mut Option<DrrError>,
        timeout: Duration,
        what: &str,
    ) -> Result<Vec<H>, ClusterError> {
        let bytes = match mine {
            Ok(h) => encode(h, &[]),
            Err(m) => encode_failed(&self.failure(m)),
        };
        let all = self.all_gather(bytes, timeout, what)?;
        let mut out = Vec::with_capacity(all.len());
        for b in &all {
            match decode::<H>(b)? {
                Ok((h, _)) => out.push(h),
                Err(f) => return Err(f.error(self.rank(), local)),
            }
        }
        Ok(out)
    }

    /// A barrier that carries each rank's outcome: Ok when every rank is, else every rank gets
    /// the first failure (this rank's own error back as it was).
    pub fn agree<V>(&mut self, mine: Result<V, DrrError>, what: &str) -> Result<V, ClusterError> {
        let (ok, mut local) = match mine {
            Ok(v) => (Some(v), None),
            Err(e) => (None, Some(e)),
        };
        let msg = local.as_ref().map(|e| e.to_string());
        let r = self.all_gather_result(
            msg.map_or(Ok(&()), Err),
            &mut local,
            self.timeout.max(SETUP_TIMEOUT),
            what,
        );
        r?;
        ok.ok_or_else(|| ClusterError::Protocol("a failure no rank reported".into()))
    }

    /// Each rank's clock offset to rank 0's (`rank0_ns = rank_ns + offset`), measured at rank
    /// 0 by ping-pong (Cristian's method: the round trip with the shortest time bounds the
    /// error by half of it). Rank 0 gets every offset and its error bound; the others get
    /// empty lists.
    fn clock_offsets(&mut self, now: &dyn Fn() -> u64) -> Result<Vec<(i64, u64)>, ClusterError> {
        const ROUNDS: usize = 5;
        let (tag, me, n) = (self.next_tag(), self.rank(), self.size());
        let what = "measuring clock offsets";
        let t = self.timeout.max(SETUP_TIMEOUT);
        if me == 0 {
            let mut out = vec![(0i64, 0u64)];
            for r in 1..n {
                let mut best: Option<(u64, i64)> = None;
                for _ in 0..ROUNDS {
                    let t0 = now();
                    let reply = self
                        .exchange(tag, vec![(r, Vec::new())], &[r], t, what)?
                        .remove(0);
                    let t1 = now();
                    let theirs = u64::from_le_bytes(
                        reply
                            .get(..8)
                            .and_then(|b| b.try_into().ok())
                            .unwrap_or([0; 8]),
                    );
                    let rtt = t1.saturating_sub(t0);
                    let offset = ((t0 as i128 + t1 as i128) / 2 - theirs as i128) as i64;
                    if best.is_none_or(|(b, _)| rtt < b) {
                        best = Some((rtt, offset));
                    }
                }
                let (rtt, offset) = best.expect("rounds");
                out.push((offset, rtt / 2));
            }
            Ok(out)
        } else {
            for _ in 0..ROUNDS {
                self.exchange(tag, Vec::new(), &[0], 2 * t, what)?;
                self.exchange(tag, vec![(0, now().to_le_bytes().to_vec())], &[], t, what)?;
            }
            Ok(Vec::new())
        }
    }
}

fn unpack(packed: &[u8]) -> Option<Vec<Vec<u8>>> {
    let n = u32::from_le_bytes(packed.get(..4)?.try_into().ok()?) as usize;
    let mut lens = Vec::with_capacity(n);
    for k in 0..n {
        let at = 4 + 8 * k;
        lens.push(u64::from_le_bytes(packed.get(at..at + 8)?.try_into().ok()?) as usize);
    }
    let mut at = 4 + 8 * n;
    let mut out = Vec::with_capacity(n);
    for l in lens {
        out.push(packed.get(at..at + l)?.to_vec());
        at += l;
    }
    Some(out)
}

/// Setup steps (reading, uploading, calibrating) wait at least this long for the slowest rank.
pub const SETUP_TIMEOUT: Duration = Duration::from_secs(600);

// ---------------------------------------------------------------------------------------------
// Devices across ranks

/// What a rank tells the others about one of its devices.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct DeviceSummary {
    local_id: usize,
    context: usize,
    platform: String,
    name: String,
    vendor: String,
    version: String,
    kind: DeviceKind,
    compute_units: u32,
    clock_mhz: u32,
    global_mem_bytes: u64,
    max_alloc_bytes: u64,
    image_support: bool,
    image3d_max: [usize; 3],
    fp64: bool,
    compute_queues: u8,
    /// Measured rays per second (calibration), if measured.
    rays_per_s: Option<f64>,
    nominal: f64,
}

impl DeviceSummary {
    fn of(d: &DeviceInfo, rays_per_s: Option<f64>) -> DeviceSummary {
        DeviceSummary {
            local_id: d.id.0,
            context: d.context.0,
            platform: d.platform.clone(),
            name: d.name.clone(),
            vendor: d.vendor.clone(),
            version: d.version.clone(),
            kind: d.kind,
            compute_units: d.compute_units,
            clock_mhz: d.clock_mhz,
            global_mem_bytes: d.global_mem_bytes,
            max_alloc_bytes: d.max_alloc_bytes,
            image_support: d.image_support,
            image3d_max: d.image3d_max,
            fp64: d.fp64,
            compute_queues: d.compute_queues,
            rays_per_s,
            nominal: d.nominal_rate(),
        }
    }

    /// The device as one of the whole cluster's: id `global`, a context of its own rank's.
    fn info(&self, global: usize, rank: usize) -> DeviceInfo {
        DeviceInfo {
            id: DeviceId(global),
            context: ContextId((rank << 20) | self.context),
            platform: self.platform.clone(),
            name: self.name.clone(),
            vendor: self.vendor.clone(),
            version: self.version.clone(),
            kind: self.kind,
            compute_units: self.compute_units,
            clock_mhz: self.clock_mhz,
            global_mem_bytes: self.global_mem_bytes,
            max_alloc_bytes: self.max_alloc_bytes,
            image_support: self.image_support,
            image3d_max: self.image3d_max,
            fp64: self.fp64,
            compute_queues: self.compute_queues,
        }
    }
}

/// The first message: who a rank is and what it renders on.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Hello {
    host: String,
    pid: u32,
    /// Digest of the graph and detector, which must be the same on every rank.
    digest: u64,
    devices: Vec<DeviceSummary>,
}

/// One rank in the cluster, as rank 0 reports it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RankInfo {
    pub rank: usize,
    pub host: String,
    pub pid: u32,
    /// Its devices, labelled as in the whole cluster (`cpu1`: the cluster's second device).
    pub devices: Vec<String>,
    /// The bricks it holds (plan summaries).
    pub parts: Vec<String>,
    /// The part of the volume it read from disk, when it did not read all of it.
    pub read: Option<Region>,
    pub setup_ns: u64,
}

/// The layout over every rank's devices, as each rank sees it.
fn shared_split(hellos: &[Hello], me: usize, local: &[DeviceInfo], balances: bool) -> SharedSplit {
    let mut devices = Vec::new();
    let mut map = Vec::new();
    let mut summaries = Vec::new();
    for (r, h) in hellos.iter().enumerate() {
        for s in &h.devices {
            devices.push(s.info(devices.len(), r));
            map.push(
                (r == me)
                    .then(|| local.iter().find(|d| d.id.0 == s.local_id).map(|d| d.id))
                    .flatten(),
            );
            summaries.push(s);
        }
    }
    // Measured rays/s when every device was measured, else nominal rates (as `rank::weights`).
    let weights = if !balances || devices.len() < 2 {
        vec![1.0; devices.len()]
    } else if summaries.iter().all(|s| s.rays_per_s.is_some()) {
        summaries
            .iter()
            .map(|s| s.rays_per_s.unwrap_or(1.0))
            .collect()
    } else {
        summaries.iter().map(|s| s.nominal).collect()
    };
    SharedSplit {
        devices,
        weights,
        local: map,
    }
}

// ---------------------------------------------------------------------------------------------
// The graphs a rank runs

/// A graph split for a cluster: what every rank renders, and what rank 0 runs on the sum.
pub struct RankGraphs {
    /// The graph with its global filters emptied (so pruned) and whole nodes whose device this
    /// rank lacks moved to the host.
    pub partial: DrrGraph,
    /// The global filters in order, run by rank 0 on the summed image.
    pub filters: Vec<(String, GlobalFilter)>,
    pub notes: Vec<String>,
}

fn clone_graph(g: &DrrGraph) -> DrrGraph {
    Graph {
        file: g.file.clone(),
        description: g.description.clone(),
        placement: g.placement.clone(),
        graph: g.graph.clone(),
        order: g.order.clone(),
        output: g.output,
    }
}

fn placeable(on: &On, devices: &[DeviceInfo]) -> bool {
    match on.request() {
        PlacementRequest::Host => true,
        req => drr_engine::plan::resolve_placement(&req, devices).is_ok(),
    }
}

/// Splits `graph` for a rank with `devices` (see [`RankGraphs`]).
pub fn rank_graphs(graph: &DrrGraph, devices: &[DeviceInfo]) -> RankGraphs {
    let mut partial = clone_graph(graph);
    let mut filters = Vec::new();
    let mut notes = Vec::new();
    for idx in graph.order.clone() {
        let name = partial.node(idx).name.clone();
        match partial.node_mut(idx) {
            DrrNode::GlobalFilter(g) => {
                let taken = GlobalFilter {
                    ops: std::mem::take(&mut g.ops),
                    on: std::mem::take(&mut g.on),
                };
                if !taken.ops.is_empty() {
                    filters.push((name, taken));
                }
            }
            DrrNode::Composite(c) if !placeable(&c.on, devices) => {
                notes.push(format!(
                    "{name}: no {:?} device on this rank; compositing on the host",
                    c.on
                ));
                c.on = On::Host;
            }
            _ => {}
        }
    }
    RankGraphs {
        partial,
        filters,
        notes,
    }
}

/// The image rank 0 filters: a source node with the summed image.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct Summed {}

/// Nodes of rank 0's filter graph: the summed image, then the graph's global filters.
#[derive(Clone, Debug, PartialEq, Deserialize)]
enum FinishNode {
    Summed(Summed),
    GlobalFilter(GlobalFilter),
}

struct FinishScene {
    detector: [usize; 2],
}

/// Bytes of the summed image, shared with the upload.
struct ImageBytes(Vec<u8>);
impl AsRef<[u8]> for ImageBytes {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}

struct FinishView {
    rows: usize,
    cols: usize,
    data: Arc<ImageBytes>,
}

impl Node for Summed {
    fn kind(&self) -> &'static str {
        "Summed"
    }
    fn inputs(&self) -> &'static [Port] {
        &[]
    }
    fn outputs(&self) -> &'static [Port] {
        IMAGE_OUT
    }
    fn describe(&self, ctx: &DescribeCtx<'_>) -> Result<Describe, NodeError> {
        let s: &FinishScene = ctx.scene()?;
        Ok(Describe {
            outputs: vec![(
                MemDesc::buffer_f32(s.detector[0] * s.detector[1]),
                Stage::Frame,
            )],
            ..Describe::default()
        })
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        let v: &FinishView = ctx.view()?;
        let out = ctx.output(0);
        let (rows, cols) = (v.rows, v.cols);
        ctx.upload(out, HostBytes::new(v.data.clone()));
        ctx.set_meta(
            out,
            rows * cols * 4,
            ImageMeta {
                rows,
                cols,
                kind: ImageKind::LineIntegral,
                window: None,
            },
        );
        Ok(())
    }
}

impl FinishNode {
    fn inner(&self) -> &dyn Node {
        match self {
            FinishNode::Summed(n) => n,
            FinishNode::GlobalFilter(n) => n,
        }
    }
}

impl Node for FinishNode {
    fn kind(&self) -> &'static str {
        self.inner().kind()
    }
    fn inputs(&self) -> &'static [Port] {
        self.inner().inputs()
    }
    fn outputs(&self) -> &'static [Port] {
        self.inner().outputs()
    }
    fn check(&self) -> Vec<ParamProblem> {
        self.inner().check()
    }
    fn is_noop(&self) -> bool {
        self.inner().is_noop()
    }
    fn placement(&self) -> PlacementRequest {
        self.inner().placement()
    }
    fn describe(&self, ctx: &DescribeCtx<'_>) -> Result<Describe, NodeError> {
        self.inner().describe(ctx)
    }
    fn record_setup(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        self.inner().record_setup(ctx)
    }
    fn record_frame(&self, ctx: &mut RecordCtx<'_>) -> Result<(), NodeError> {
        self.inner().record_frame(ctx)
    }
}

/// Rank 0's global filters, as a session of their own on rank 0's devices (the same kernels,
/// on the same placement, as in one process).
struct Finish<B: Backend> {
    session: Session<B, FinishNode>,
}

impl<B: Backend> Finish<B> {
    fn new(
        exec: &Executor<B>,
        filters: &[(String, GlobalFilter)],
        devices: &[DeviceInfo],
        detector: [usize; 2],
        notes: &mut Vec<String>,
    ) -> Result<Option<Finish<B>>, DrrError> {
        if filters.is_empty() {
            return Ok(None);
        }
        let mut nodes = String::from("\"summed!\": Summed(),\n");
        let mut edges = String::new();
        let mut prev = "summed!".to_string();
        for (name, f) in filters {
            let mut on = f.on.clone();
            if !placeable(&on, devices) {
                notes.push(format!(
                    "{name}: no {on:?} device on rank 0; filtering on the host"
                ));
                on = On::Host;
            }
            nodes.push_str(&format!(
                "{name:?}: GlobalFilter(ops: {}, on: {}),\n",
                ron(&f.ops)?,
                ron(&on)?
            ));
            edges.push_str(&format!("({prev:?}, {name:?}),\n"));
            prev = name.clone();
        }
        let text = format!("(version: 1, nodes: {{\n{nodes}}}, edges: [\n{edges}])");
        let graph = Arc::new(Graph::<FinishNode>::parse("rank 0 global filters", &text)?);
        let scene = Arc::new(FinishScene { detector });
        let plan = drr_engine::Plan::build(&graph, devices, &vec![1.0; devices.len()], &*scene)?;
        let session = Session::new(exec, graph, plan, scene)?;
        Ok(Some(Finish { session }))
    }

    fn run(
        &mut self,
        rows: usize,
        cols: usize,
        data: Vec<f32>,
    ) -> Result<(Image, Frame), DrrError> {
        let view = FinishView {
            rows,
            cols,
            data: Arc::new(ImageBytes(f32_bytes(&data))),
        };
        let frame = self.session.render(&view)?;
        let meta = frame
            .output_meta
            .as_ref()
            .and_then(|m| m.downcast_ref::<ImageMeta>())
            .copied()
            .ok_or_else(|| DrrError::Invalid("the global filters left no image shape".into()))?;
        let n = meta.rows * meta.cols;
        let data = f32s(&frame.output.bytes()[..n * 4]);
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(DrrError::Invalid(format!(
                "pixel ({}, {}) is {} (not finite)",
                i / cols,
                i % cols,
                data[i]
            )));
        }
        Ok((
            Image {
                rows: meta.rows,
                cols: meta.cols,
                kind: meta.kind,
                window: meta.window,
                data,
            },
            frame,
        ))
    }
}

/// RON text of a value, for the filter graph's text.
fn ron<T: Serialize>(v: &T) -> Result<String, DrrError> {
    ron::to_string(v).map_err(|e| DrrError::Invalid(format!("rank 0 filter graph: {e}")))
}

// ---------------------------------------------------------------------------------------------
// Compositing

/// How partial images are summed across ranks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Compositing {
    /// Direct send for more than two ranks and detectors of 512 x 512 pixels or more, else
    /// gather.
    #[default]
    Auto,
    /// Every rank sends its partial image (the bounding box of its non-zero pixels) to rank 0,
    /// which adds them.
    Gather,
    /// The rows are cut into one band per rank; every rank sends each band's non-zero box to
    /// its owner, the owners add in parallel and send their band to rank 0.
    DirectSend,
}

impl Compositing {
    /// The scheme used for `ranks` ranks and `pixels` pixels.
    pub fn resolve(self, ranks: usize, pixels: usize) -> Compositing {
        match self {
            Compositing::Auto if ranks > 2 && pixels >= 512 * 512 => Compositing::DirectSend,
            Compositing::Auto => Compositing::Gather,
            s => s,
        }
    }
}

/// A rectangle of pixels: rows [row0, row0 + rows), cols [col0, col0 + cols).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
struct Rect {
    row0: usize,
    col0: usize,
    rows: usize,
    cols: usize,
}

/// Rows [r0, r1) of band `b` of `n` over `rows` rows.
fn band(b: usize, n: usize, rows: usize) -> (usize, usize) {
    (b * rows / n, (b + 1) * rows / n)
}

/// The bounding box of the non-zero pixels of `image` (`cols` wide) in rows [r0, r1).
fn nonzero_box(image: &[f32], cols: usize, (r0, r1): (usize, usize)) -> Rect {
    let (mut lo_r, mut hi_r, mut lo_c, mut hi_c) = (usize::MAX, 0, usize::MAX, 0);
    for r in r0..r1 {
        let row = &image[r * cols..(r + 1) * cols];
        let Some(first) = row.iter().position(|&v| v != 0.0) else {
            continue;
        };
        let last = row.iter().rposition(|&v| v != 0.0).unwrap_or(first);
        lo_r = lo_r.min(r);
        hi_r = r + 1;
        lo_c = lo_c.min(first);
        hi_c = hi_c.max(last + 1);
    }
    if lo_r == usize::MAX {
        Rect::default()
    } else {
        Rect {
            row0: lo_r,
            col0: lo_c,
            rows: hi_r - lo_r,
            cols: hi_c - lo_c,
        }
    }
}

fn crop(image: &[f32], cols: usize, r: Rect) -> Vec<f32> {
    let mut out = Vec::with_capacity(r.rows * r.cols);
    for row in r.row0..r.row0 + r.rows {
        out.extend_from_slice(&image[row * cols + r.col0..row * cols + r.col0 + r.cols]);
    }
    out
}

/// Adds `data` (covering `r`, in image coordinates) into `acc`, which covers rows from `row0`.
fn add_rect(acc: &mut [f32], cols: usize, row0: usize, r: Rect, data: &[f32]) {
    for k in 0..r.rows {
        let dst = &mut acc[(r.row0 + k - row0) * cols + r.col0..][..r.cols];
        for (d, s) in dst.iter_mut().zip(&data[k * r.cols..(k + 1) * r.cols]) {
            *d += *s;
        }
    }
}

/// What a rank says about its frame, with its pixels.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct RankFrame {
    /// Its partial render, host wall time.
    render_ns: u64,
    /// When the partial image was ready, in its own clock.
    done_ns: u64,
    /// March time of each of its devices (its order in the cluster), ns.
    march_ns: Vec<Option<u64>>,
    rect: Rect,
}

/// Rank 0's word after each frame, to every rank.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Status {
    failed: Option<Failure>,
    /// New weights for every device of the cluster (the Dynamic policy re-splits).
    rebalance: Option<Vec<f64>>,
}

/// Where a frame's time went, measured at rank 0 (all ns).
#[derive(Clone, Debug, Default, Serialize)]
pub struct CompositeStats {
    pub scheme: Compositing,
    /// Each rank's partial render (host wall).
    pub render_ns: Vec<u64>,
    /// From the last rank's partial image being ready to rank 0 having the sum (rank clocks
    /// aligned by the offsets measured at setup): the compositing cost on the critical path.
    pub composite_ns: u64,
    /// Rank 0's own steps: the exchange (waiting included), adding, collecting the bands.
    pub exchange_ns: u64,
    pub sum_ns: u64,
    pub collect_ns: u64,
    /// The global filters on the sum.
    pub filter_ns: u64,
    /// Pixel bytes rank 0 received.
    pub bytes_in: usize,
    /// Pixel bytes every rank sent, summed.
    pub bytes_moved: usize,
    /// March time of every device of the cluster (cluster order).
    pub march_ns: Vec<Option<u64>>,
}

/// A span of the cluster's own work on a rank, for its trace (its executor's clock).
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Span {
    name: String,
    frame: u64,
    start_ns: u64,
    end_ns: u64,
    bytes: usize,
}

/// A test hook (`DRR_MPI_FAULT` in the CLI): this rank fails, hangs or exits at a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fault {
    pub rank: usize,
    /// Frame number, counting the warm-up frame as 0.
    pub frame: u64,
    pub kind: FaultKind,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaultKind {
    /// Reports an error (the others report the rank's failure).
    Fail,
    /// Stops answering (the others time out naming it).
    Hang,
    /// Exits at once, without a word (under MPI, mpirun ends the job and names it).
    Exit,
}

impl Fault {
    /// `rank=R,frame=F,kind=fail|hang|exit`.
    pub fn parse(s: &str) -> Result<Fault, String> {
        let mut f = Fault {
            rank: 0,
            frame: 0,
            kind: FaultKind::Fail,
        };
        for kv in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| format!("`{kv}`: expected key=value"))?;
            match k {
                "rank" => f.rank = v.parse().map_err(|_| format!("rank `{v}`"))?,
                "frame" => f.frame = v.parse().map_err(|_| format!("frame `{v}`"))?,
                "kind" => {
                    f.kind = match v {
                        "fail" => FaultKind::Fail,
                        "hang" => FaultKind::Hang,
                        "exit" => FaultKind::Exit,
                        _ => return Err(format!("kind `{v}`: fail, hang or exit")),
                    }
                }
                _ => return Err(format!("unknown key `{k}` (rank, frame, kind)")),
            }
        }
        Ok(f)
    }
}

// ---------------------------------------------------------------------------------------------
// The cluster renderer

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
    comm: Comm<T>,
    renderer: Renderer<B>,
    finish: Option<Finish<B>>,
    balancer: Option<Balancer>,
    compositing: Compositing,
    /// Cluster device index range of each rank.
    device_ranges: Vec<std::ops::Range<usize>>,
    ranks: Vec<RankInfo>,
    /// Rank 0: each rank's clock offset to rank 0's and its error bound (ns).
    offsets: Vec<(i64, u64)>,
    frames: u64,
    trace: Option<Trace>,
    spans: Vec<Span>,
    fault: Option<Fault>,
    pub notes: Vec<String>,
}

fn digest(graph: &DrrGraph, detector: [usize; 2]) -> u64 {
    use std::hash::{DefaultHasher, Hash, Hasher};
    let mut h = DefaultHasher::new();
    for (_, n) in graph.nodes() {
        n.name.hash(&mut h);
        format!("{:?}", n.node).hash(&mut h);
    }
    detector.hash(&mut h);
    h.finish()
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

    fn span(&mut self, name: &str, start_ns: u64, bytes: usize) {
        let end_ns = self.renderer.session().executor().now_ns();
        if self.trace.is_some() {
            self.spans.push(Span {
                name: name.into(),
                frame: self.frames,
                start_ns,
                end_ns,
                bytes,
            });
        }
    }

    fn now(&self) -> u64 {
        self.renderer.session().executor().now_ns()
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

    /// Writes one Perfetto trace of every rank's frames (all ranks call it): each rank is a
    /// group of processes named `rank R (host)`, its host process has an `mpi` thread with the
    /// compositing spans, and every rank's clock is moved onto rank 0's. Rank 0 writes `path`
    /// and returns it.
    pub fn write_trace(&mut self, path: &Path) -> Result<Option<PathBuf>, ClusterError> {
        let me = self.comm.rank();
        let mut json = match &self.trace {
            Some(t) => t.to_chrome_json(),
            None => json!({"traceEvents": [], "otherData": {}}),
        };
        if let Some(events) = json["traceEvents"].as_array_mut() {
            events.push(json!({"ph": "M", "name": "thread_name", "pid": 1, "tid": MPI_TID, "args": {"name": "mpi"}}));
            events.push(
                json!({"ph": "M", "name": "thread_sort_index", "pid": 1, "tid": MPI_TID, "args": {"sort_index": 1}}),
            );
            for s in &self.spans {
                events.push(json!({
                    "ph": "X", "cat": "mpi", "name": s.name, "pid": 1, "tid": MPI_TID,
                    "ts": s.start_ns as f64 / 1000.0, "dur": (s.end_ns - s.start_ns) as f64 / 1000.0,
                    "args": {"frame": s.frame, "bytes": s.bytes, "rank": me},
                }));
            }
        }
        let bytes = serde_json::to_vec(&json).map_err(|e| ClusterError::Protocol(e.to_string()))?;
        let all = self.comm.all_gather(
            bytes,
            self.comm.timeout.max(SETUP_TIMEOUT),
            "collecting traces",
        )?;
        if me != 0 {
            return Ok(None);
        }
        let mut parts = Vec::new();
        for (r, b) in all.iter().enumerate() {
            let v: Value =
                serde_json::from_slice(b).map_err(|e| ClusterError::Protocol(e.to_string()))?;
            let host = self.ranks.get(r).map_or("?", |i| i.host.as_str());
            parts.push((
                format!("rank {r} ({host})"),
                self.offsets.get(r).map_or(0, |o| o.0),
                v,
            ));
        }
        let mut merged = drr_engine::trace::merge_chrome(&parts);
        merged["otherData"]["clock_offsets_to_rank0"] = json!(
            self.offsets
                .iter()
                .enumerate()
                .map(|(r, (o, e))| json!({"rank": r, "offset_ns": o, "error_bound_ns": e}))
                .collect::<Vec<_>>()
        );
        merged["otherData"]["clock_method"] = json!(
            "Cristian: ping-pong from rank 0 at setup; offset from the shortest of 5 round trips, error within half of it"
        );
        let out = serde_json::to_vec(&merged).map_err(|e| ClusterError::Protocol(e.to_string()))?;
        crate::output::write_atomic(path, &out)?;
        Ok(Some(path.to_path_buf()))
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

/// The Chrome thread of a rank's compositing spans (in its host process).
const MPI_TID: u64 = 1_000_000;

/// The voxels this rank's bricks read: the union of their stored boxes (core and halo).
fn bricks_region(
    graph: &DrrGraph,
    devices: &[DeviceInfo],
    share: &SharedSplit,
    probe: &Arc<Volume>,
    detector: [usize; 2],
) -> Result<Region, DrrError> {
    let scene = Scene {
        volume: probe.clone(),
        detector,
    };
    let plan = drr_engine::Plan::build_shared(
        graph,
        devices,
        &share.local_weights(devices),
        &scene,
        Some(share),
    )?;
    Ok(plan
        .parts
        .iter()
        .filter_map(|p| p.info.downcast_ref::<BrickPart>())
        .map(|b| Region {
            start: b.brick.stored_start,
            end: b.brick.stored_end,
        })
        .fold(Region::EMPTY, |a, b| a.union(&b)))
}
