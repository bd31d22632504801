//! The layout over every rank's devices: what a rank tells the others of its devices, the
//! brick split they all compute from that, and the graphs a rank runs.

use std::sync::Arc;

use drr_engine::{
    ContextId, DeviceId, DeviceInfo, DeviceKind, Graph, PlacementRequest, SharedSplit,
};
use serde::{Deserialize, Serialize};

use crate::io::Region;
use crate::render::{DrrError, DrrGraph};
use crate::vocab::{DrrNode, GlobalFilter, On, Subject};
use crate::volume::Volume;

/// What a rank tells the others about one of its devices.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct DeviceSummary {
    pub(super) local_id: usize,
    pub(super) context: usize,
    pub(super) platform: String,
    pub(super) name: String,
    pub(super) vendor: String,
    pub(super) version: String,
    pub(super) kind: DeviceKind,
    pub(super) compute_units: u32,
    pub(super) clock_mhz: u32,
    pub(super) global_mem_bytes: u64,
    pub(super) max_alloc_bytes: u64,
    pub(super) image_support: bool,
    pub(super) image3d_max: [usize; 3],
    pub(super) fp64: bool,
    pub(super) compute_queues: u8,
    /// Measured rays per second (calibration), if measured.
    pub(super) rays_per_s: Option<f64>,
    pub(super) nominal: f64,
}

impl DeviceSummary {
    pub(super) fn of(d: &DeviceInfo, rays_per_s: Option<f64>) -> DeviceSummary {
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
    pub(super) fn info(&self, global: usize, rank: usize) -> DeviceInfo {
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
pub(super) struct Hello {
    pub(super) host: String,
    pub(super) pid: u32,
    /// Digest of the graph and detector, which must be the same on every rank.
    pub(super) digest: u64,
    pub(super) devices: Vec<DeviceSummary>,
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
pub(super) fn shared_split(
    hellos: &[Hello],
    me: usize,
    local: &[DeviceInfo],
    balances: bool,
) -> SharedSplit {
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
    // Measured rays/s when every device was measured, else nominal rates (as
    // `calibration::weights`).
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

pub(super) fn digest(graph: &DrrGraph, detector: [usize; 2]) -> u64 {
    use std::hash::{DefaultHasher, Hash, Hasher};
    let mut h = DefaultHasher::new();
    for (_, n) in graph.nodes() {
        n.name.hash(&mut h);
        format!("{:?}", n.node).hash(&mut h);
    }
    detector.hash(&mut h);
    h.finish()
}

/// A graph split for a cluster: what every rank renders, and what rank 0 runs on the sum.
pub struct RankGraphs {
    /// The graph with its global filters emptied (so pruned) and whole nodes whose device this
    /// rank lacks moved to the host.
    pub partial: DrrGraph,
    /// The global filters in order, run by rank 0 on the summed image.
    pub filters: Vec<(String, GlobalFilter)>,
    pub notes: Vec<String>,
}

pub(super) fn clone_graph(g: &DrrGraph) -> DrrGraph {
    Graph {
        file: g.file.clone(),
        description: g.description.clone(),
        placement: g.placement.clone(),
        graph: g.graph.clone(),
        order: g.order.clone(),
        output: g.output,
    }
}

pub(super) fn placeable(on: &On, devices: &[DeviceInfo]) -> bool {
    match on.request() {
        PlacementRequest::Host => true,
        req => drr_engine::plan::resolve_placement(&req, devices).is_ok(),
    }
}

/// Refuses graphs whose image is not the sum of the ranks' images: the cluster adds partial
/// images before rank 0's global filters, and a `Polychromatic` node (exp of per-material
/// sums, added over energies) on each rank's partial line integrals would give another image.
pub fn check_linear(graph: &DrrGraph) -> Result<(), DrrError> {
    match graph
        .nodes()
        .find(|(_, n)| matches!(n.node, DrrNode::Polychromatic(_)))
    {
        Some((_, n)) => Err(crate::physics::PhysicsError::Graph(format!(
            "{}: a Polychromatic node is not a sum of partial images, so it cannot render \
             across MPI ranks; render physics (--spectrum) on one host",
            n.name
        ))
        .into()),
        None => Ok(()),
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

/// The voxels this rank's bricks read: the union of their stored boxes (core and halo).
pub(super) fn bricks_region(
    graph: &DrrGraph,
    devices: &[DeviceInfo],
    share: &SharedSplit,
    probe: &Arc<Volume>,
    detector: [usize; 2],
) -> Result<Region, DrrError> {
    let subject = Subject {
        volume: probe.clone(),
        detector,
        batch: 1,
    };
    let plan = drr_engine::Plan::build_shared(
        graph,
        devices,
        &share.local_weights(devices),
        &subject,
        Some(share),
    )?;
    Ok(plan
        .parts
        .iter()
        .map(|p| Region {
            start: p.info.brick.stored_start,
            end: p.info.brick.stored_end,
        })
        .fold(Region::EMPTY, |a, b| a.union(&b)))
}
