//! Validated graph + devices -> [`Plan`]: one instance per node (per part for per-part nodes),
//! the resource each output port writes, and explicit host staging wherever data crosses
//! between contexts or between a device and the host.

use std::any::Any;
use std::collections::HashMap;
use std::fmt;

use petgraph::stable_graph::NodeIndex;
use serde::Serialize;

use crate::device::{DeviceId, DeviceInfo, Placement};
use crate::graph::Graph;
use crate::mem::{MemDesc, ResourceDecl, ResourceId};
use crate::node::{DeviceSelector, Node, NodeError, Part, PlacementRequest, Role, Stage};

pub use crate::node::{PartView, Split};

pub type Scene = dyn Any + Send + Sync;

fn downcast<'a, T: 'static>(v: &'a Scene, what: &str) -> Result<&'a T, NodeError> {
    v.downcast_ref::<T>().ok_or_else(|| {
        NodeError::new(format!(
            "{what} has the wrong type for this node (expected {})",
            std::any::type_name::<T>()
        ))
    })
}

/// What a split node sees when it decides the parts.
pub struct SplitCtx<'a> {
    pub devices: &'a [DeviceInfo],
    /// Relative speed of each device (same order), used to size parts.
    pub weights: &'a [f64],
    pub scene: &'a Scene,
    /// The largest halo any per-part node downstream reads.
    pub halo: usize,
    /// Part boundaries must be multiples of this.
    pub alignment: usize,
}

impl SplitCtx<'_> {
    pub fn scene<T: 'static>(&self) -> Result<&T, NodeError> {
        downcast(self.scene, "scene")
    }
}

/// What a node sees when it sizes one instance's outputs.
pub struct DescribeCtx<'a> {
    pub label: &'a str,
    pub device: Option<&'a DeviceInfo>,
    pub part: Option<&'a Part>,
    /// The part as upstream nodes left it (see [`crate::node::Describe::part_view`]).
    pub view: Option<&'a PartView>,
    pub scene: &'a Scene,
    /// Descriptions of the resources on each input port (several for a gather port).
    pub inputs: Vec<Vec<MemDesc>>,
    /// The plan streams the parts through a few resident slots per device.
    pub streaming: bool,
}

impl DescribeCtx<'_> {
    pub fn scene<T: 'static>(&self) -> Result<&T, NodeError> {
        downcast(self.scene, "scene")
    }
    pub fn part_info<T: 'static>(&self) -> Result<&T, NodeError> {
        let part = self
            .part
            .ok_or_else(|| NodeError::new(format!("{} is not a per-part instance", self.label)))?;
        let info: &(dyn Any + Send + Sync) = match self.view {
            Some(v) => &*v.0,
            None => &*part.info,
        };
        info.downcast_ref::<T>()
            .ok_or_else(|| NodeError::new("part info has the wrong type"))
    }
    pub fn input(&self, port: usize) -> Result<MemDesc, NodeError> {
        self.inputs
            .get(port)
            .and_then(|v| v.first())
            .copied()
            .ok_or_else(|| NodeError::new(format!("{}: input {port} has no resource", self.label)))
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub enum InstanceKind {
    /// An instance of a graph node.
    Node(usize),
    /// Engine-inserted transfer of `inputs[0][0]` to `outputs[0]` through or to the host.
    Stage,
}

#[derive(Clone, Debug, Serialize)]
pub struct Instance {
    /// `name` for whole nodes, `name[part]` for per-part ones, `stage[...]` for transfers.
    pub label: String,
    pub kind: InstanceKind,
    pub part: Option<usize>,
    pub placement: Placement,
    pub inputs: Vec<Vec<ResourceId>>,
    pub outputs: Vec<ResourceId>,
    pub scratch: Vec<ResourceId>,
    pub host_scratch: Vec<ResourceId>,
    /// The compute queue of its device it runs on: per-part instances take the device's
    /// queues in turn by part, so one part's chain stays on one queue; all else runs on 0.
    pub compute_lane: u8,
    /// The part as this instance sees it, when an upstream node changed it.
    #[serde(skip)]
    pub view: Option<PartView>,
}

impl Instance {
    pub fn node_index(&self) -> Option<NodeIndex> {
        match self.kind {
            InstanceKind::Node(i) => Some(NodeIndex::new(i)),
            InstanceKind::Stage => None,
        }
    }
}

#[derive(Debug, Clone, thiserror::Error)]
#[error("planning {label}: {message}")]
pub struct PlanError {
    pub label: String,
    pub message: String,
}

fn plan_err(label: &str, message: impl fmt::Display) -> PlanError {
    PlanError {
        label: label.to_string(),
        message: message.to_string(),
    }
}

/// Node instances, resources and transfers for one graph on one set of devices.
#[derive(Debug)]
pub struct Plan {
    pub devices: Vec<DeviceInfo>,
    pub parts: Vec<Part>,
    /// Instances in recording order: whole nodes before the split, then every part's chain of
    /// per-part instances (part by part, so a streamed slot is reused in order), then the rest.
    pub instances: Vec<Instance>,
    pub resources: Vec<ResourceDecl>,
    /// Which stage writes each resource (indexed by resource id).
    pub written_in: Vec<Stage>,
    /// The frame image, on the host.
    pub output: ResourceId,
    /// Nodes removed because they have nothing to do.
    pub pruned: Vec<String>,
    /// Streaming: parts share `slots` resource sets per device and setup runs every frame.
    pub stream_slots: Option<usize>,
    /// Why the split departed from the layout it was asked for (see [`Split::fallback`]).
    pub fallback: Option<String>,
    /// Resources only setup reads: freed once setup is done.
    pub setup_only: Vec<ResourceId>,
}

enum Wire {
    Whole(ResourceId),
    Parts(Vec<ResourceId>),
}

struct Builder<'a> {
    devices: &'a [DeviceInfo],
    instances: Vec<Instance>,
    resources: Vec<ResourceDecl>,
    written_in: Vec<Stage>,
    staged: HashMap<(ResourceId, Placement), ResourceId>,
    /// Streaming: (node, output/scratch key, device, slot) -> shared resource.
    slots: HashMap<(usize, String, DeviceId, usize), ResourceId>,
}

impl Builder<'_> {
    fn context(&self, p: Placement) -> Option<crate::device::ContextId> {
        p.device().map(|d| {
            self.devices
                .iter()
                .find(|i| i.id == d)
                .expect("planned device")
                .context
        })
    }

    fn add_resource(
        &mut self,
        label: String,
        placement: Placement,
        desc: MemDesc,
        stage: Stage,
    ) -> ResourceId {
        let id = ResourceId(self.resources.len());
        self.resources.push(ResourceDecl {
            id,
            label,
            placement,
            desc,
        });
        self.written_in.push(stage);
        id
    }

    /// A resource for a streamed part: the slot's, grown to fit, or a new one.
    fn slot_resource(
        &mut self,
        key: (usize, String, DeviceId, usize),
        label: String,
        placement: Placement,
        desc: MemDesc,
        stage: Stage,
    ) -> Result<ResourceId, PlanError> {
        if let Some(&r) = self.slots.get(&key) {
            let have = &mut self.resources[r.0].desc;
            match (*have, desc) {
                (MemDesc::Buffer { bytes: a }, MemDesc::Buffer { bytes: b }) => {
                    *have = MemDesc::Buffer { bytes: a.max(b) }
                }
                (a, b) if a == b => {}
                _ => {
                    return Err(plan_err(
                        &label,
                        "streamed parts in one slot need equal 3D images",
                    ));
                }
            }
            return Ok(r);
        }
        let r = self.add_resource(format!("{label}@slot{}", key.3), placement, desc, stage);
        self.slots.insert(key, r);
        Ok(r)
    }

    /// A resource with `res`'s contents that commands at `at` can access, staging through the
    /// host when `res` lives elsewhere. Memoised so a fan-out stages once.
    fn reach(&mut self, res: ResourceId, at: Placement) -> Result<ResourceId, PlanError> {
        let home = self.resources[res.0].placement;
        let reachable = match (home, at) {
            (Placement::Host, Placement::Host) => true,
            (Placement::Device(_), Placement::Device(_)) => self.context(home) == self.context(at),
            _ => false,
        };
        if reachable {
            return Ok(res);
        }
        if let Some(&r) = self.staged.get(&(res, at)) {
            return Ok(r);
        }
        let desc = self.resources[res.0].desc;
        let label = self.resources[res.0].label.clone();
        if desc.is_image() {
            return Err(plan_err(
                &label,
                "a 3D image cannot be staged between contexts",
            ));
        }
        let stage = self.written_in[res.0];
        let out = match (home, at) {
            // Device to host: a download on the producing device's transfer queue.
            (Placement::Device(d), Placement::Host) => self.stage(
                res,
                Placement::Device(d),
                Placement::Host,
                &label,
                desc,
                stage,
            ),
            // Host to device: an upload on the consuming device.
            (Placement::Host, Placement::Device(d)) => {
                self.stage(res, Placement::Device(d), at, &label, desc, stage)
            }
            // Across contexts: down to the host, then up, both visible in the plan.
            (Placement::Device(_), Placement::Device(_)) => {
                let host = self.reach(res, Placement::Host)?;
                return self.reach(host, at);
            }
            (Placement::Host, Placement::Host) => unreachable!(),
        };
        self.staged.insert((res, at), out);
        Ok(out)
    }

    fn stage(
        &mut self,
        src: ResourceId,
        runs_on: Placement,
        dst_at: Placement,
        label: &str,
        desc: MemDesc,
        stage: Stage,
    ) -> ResourceId {
        let where_to = match dst_at {
            Placement::Host => "host".to_string(),
            Placement::Device(d) => self
                .devices
                .iter()
                .find(|i| i.id == d)
                .map_or("?".into(), |i| i.label()),
        };
        let inst_label = format!("stage[{label}->{where_to}]");
        let dst = self.add_resource(format!("{inst_label}.out"), dst_at, desc, stage);
        self.instances.push(Instance {
            label: inst_label,
            kind: InstanceKind::Stage,
            part: None,
            placement: runs_on,
            inputs: vec![vec![src]],
            outputs: vec![dst],
            scratch: Vec::new(),
            host_scratch: Vec::new(),
            compute_lane: 0,
            view: None,
        });
        dst
    }
}

/// Per input resource of an instance: the port it arrived on, and whether the node reads it
/// only during setup.
struct Use {
    instance: usize,
    setup_only: bool,
}

/// A split shared by several processes (for example MPI ranks, each with its own devices): the
/// split node sizes the parts over every process's devices, and each process plans only the
/// parts placed on its own. Every process computes the same split from the same inputs, so
/// together they hold each part exactly once.
#[derive(Clone, Debug)]
pub struct SharedSplit {
    /// Every process's devices, in the order the split sizes them; ids unique among them.
    pub devices: Vec<DeviceInfo>,
    /// Relative speed of each of `devices`.
    pub weights: Vec<f64>,
    /// For each of `devices`, the device of this process that holds its parts, if it is ours.
    pub local: Vec<Option<DeviceId>>,
}

impl SharedSplit {
    /// The weights of this process's devices, in `devices` order of the local ids they map to.
    pub fn local_weights(&self, devices: &[DeviceInfo]) -> Vec<f64> {
        devices
            .iter()
            .map(|d| {
                self.local
                    .iter()
                    .position(|l| *l == Some(d.id))
                    .and_then(|k| self.weights.get(k))
                    .copied()
                    .unwrap_or(0.0)
            })
            .collect()
    }
}

impl Plan {
    /// Plans `graph` on `devices` (all of them may receive parts), with `weights` the relative
    /// speed of each device.
    pub fn build<N: Node>(
        graph: &Graph<N>,
        devices: &[DeviceInfo],
        weights: &[f64],
        scene: &Scene,
    ) -> Result<Plan, PlanError> {
        Plan::build_shared(graph, devices, weights, scene, None)
    }

    /// As [`Plan::build`]; with `shared`, the split is sized over `shared.devices` and only the
    /// parts on devices that map to ours are planned (possibly none: the gather nodes then
    /// see no parts).
    pub fn build_shared<N: Node>(
        graph: &Graph<N>,
        devices: &[DeviceInfo],
        weights: &[f64],
        scene: &Scene,
        shared: Option<&SharedSplit>,
    ) -> Result<Plan, PlanError> {
        let mut b = Builder {
            devices,
            instances: Vec::new(),
            resources: Vec::new(),
            written_in: Vec::new(),
            staged: HashMap::new(),
            slots: HashMap::new(),
        };
        let mut wires: HashMap<(NodeIndex, usize), Wire> = HashMap::new();
        let mut parts: Vec<Part> = Vec::new();
        let mut stream_slots = None;
        let mut fallback = None;
        let mut pruned = Vec::new();
        let mut uses: HashMap<ResourceId, Vec<Use>> = HashMap::new();

        // Nodes in three groups: whole nodes before any per-part node, the per-part nodes,
        // and the rest; per-part nodes are instantiated part by part.
        let is_per_part = |idx: NodeIndex| matches!(graph.role(idx), Role::Split | Role::PerPart);
        let first_part = graph
            .order
            .iter()
            .position(|&i| is_per_part(i))
            .unwrap_or(graph.order.len());
        let prefix: Vec<NodeIndex> = graph.order[..first_part].to_vec();
        let per_part: Vec<NodeIndex> = graph.order[first_part..]
            .iter()
            .copied()
            .filter(|&i| is_per_part(i))
            .collect();
        let suffix: Vec<NodeIndex> = graph.order[first_part..]
            .iter()
            .copied()
            .filter(|&i| !is_per_part(i))
            .collect();

        // Instantiates one node (for `part`, or whole), wiring, staging and describing it.
        let mut views: HashMap<ResourceId, PartView> = HashMap::new();
        let mut instantiate = |b: &mut Builder<'_>,
                               wires: &mut HashMap<(NodeIndex, usize), Wire>,
                               uses: &mut HashMap<ResourceId, Vec<Use>>,
                               parts: &[Part],
                               stream: Option<usize>,
                               idx: NodeIndex,
                               part: Option<usize>|
         -> Result<(), PlanError> {
            let gn = graph.node(idx);
            let node = &gn.node;
            // Pruned no-ops pass their single input through.
            if node.is_noop()
                && node.inputs().len() == 1
                && node.outputs().len() == 1
                && node.inputs()[0].kind == node.outputs()[0].kind
            {
                let (src, sp) = graph
                    .source_of(idx, 0)
                    .ok_or_else(|| plan_err(&gn.name, "no input"))?;
                let w = match (&wires[&(src, sp)], part) {
                    (Wire::Whole(r), _) => Wire::Whole(*r),
                    (Wire::Parts(v), Some(p)) => Wire::Parts(vec![v[p]]),
                    (Wire::Parts(v), None) => Wire::Parts(v.clone()),
                };
                match (wires.get_mut(&(idx, 0)), w) {
                    (Some(Wire::Parts(v)), Wire::Parts(mut w)) => v.append(&mut w),
                    (_, w) => {
                        wires.insert((idx, 0), w);
                    }
                }
                return Ok(());
            }
            let label = match part {
                Some(p) => format!("{}[{p}]", gn.name),
                None => gn.name.clone(),
            };
            let mut raw_inputs = Vec::new();
            for k in 0..node.inputs().len() {
                let (src, sp) = graph
                    .source_of(idx, k)
                    .ok_or_else(|| plan_err(&label, format!("input {k} not connected")))?;
                raw_inputs.push(match (&wires[&(src, sp)], part) {
                    (Wire::Whole(r), _) => vec![*r],
                    (Wire::Parts(v), Some(p)) => vec![v[p]],
                    (Wire::Parts(v), None) => v.clone(),
                });
            }
            let placement = match part {
                Some(p) => Placement::Device(parts[p].device),
                None => match node.placement() {
                    PlacementRequest::WithInputs => with_inputs(
                        raw_inputs
                            .iter()
                            .flatten()
                            .map(|r| b.resources[r.0].placement),
                    ),
                    req => resolve_placement(&req, devices).map_err(|e| plan_err(&gn.name, e))?,
                },
            };
            // Inputs, staged to where this instance runs.
            let mut inputs = Vec::new();
            for raw in &raw_inputs {
                let mut staged = Vec::new();
                for &r in raw {
                    staged.push(b.reach(r, placement)?);
                }
                inputs.push(staged);
            }
            let device = placement
                .device()
                .map(|d| devices.iter().find(|i| i.id == d).expect("device"));
            // The part as the first upstream node that changed it left it.
            let view: Option<PartView> =
                inputs.iter().flatten().find_map(|r| views.get(r).cloned());
            let ctx = DescribeCtx {
                label: &label,
                device,
                part: part.map(|p| &parts[p]),
                view: view.as_ref(),
                scene,
                inputs: inputs
                    .iter()
                    .map(|v| v.iter().map(|r| b.resources[r.0].desc).collect())
                    .collect(),
                streaming: stream.is_some(),
            };
            let d = node.describe(&ctx).map_err(|e| plan_err(&label, e))?;
            if d.outputs.len() != node.outputs().len() {
                return Err(plan_err(
                    &label,
                    "describe returned the wrong number of outputs",
                ));
            }
            // The slot of a streamed part: its rank among the parts on its device.
            let slot = match (stream, part) {
                (Some(s), Some(p)) => Some(
                    parts[..p]
                        .iter()
                        .filter(|q| q.device == parts[p].device)
                        .count()
                        % s.max(1),
                ),
                _ => None,
            };
            let mut outputs = Vec::new();
            for (k, (desc, stage)) in d.outputs.iter().enumerate() {
                let name = format!("{label}.{}", node.outputs()[k].name);
                // In place: the input's own resource, when it came unstaged from a producer
                // whose output nothing else reads, written in the same stage.
                let in_place = d.in_place.filter(|_| k == 0).and_then(|port| {
                    let r = *inputs.get(port)?.first()?;
                    let (src, sp) = graph.source_of(idx, port)?;
                    let consumers = graph
                        .graph
                        .edges(src)
                        .filter(|e| petgraph::visit::EdgeRef::weight(e).from_port == sp)
                        .count();
                    let single = consumers == 1 && raw_inputs[port].first() == Some(&r);
                    (single
                        && b.written_in[r.0] == *stage
                        && b.resources[r.0].desc.bytes() >= desc.bytes())
                    .then_some(r)
                });
                let r = match (in_place, slot, stage) {
                    (Some(r), _, _) => r,
                    (None, Some(s), Stage::Setup) => {
                        let dev = placement.device().expect("parts are on devices");
                        b.slot_resource(
                            (idx.index(), format!("out{k}"), dev, s),
                            name,
                            placement,
                            *desc,
                            *stage,
                        )?
                    }
                    _ => b.add_resource(name, placement, *desc, *stage),
                };
                outputs.push(r);
            }
            let mut scratch = Vec::new();
            for (name, desc) in &d.scratch {
                let label = format!("{label}.{name}");
                scratch.push(match slot {
                    Some(s) => {
                        let dev = placement.device().expect("parts are on devices");
                        b.slot_resource(
                            (idx.index(), format!("scratch.{name}"), dev, s),
                            label,
                            placement,
                            *desc,
                            Stage::Setup,
                        )?
                    }
                    None => b.add_resource(label, placement, *desc, Stage::Setup),
                });
            }
            let host_scratch = d
                .host_scratch
                .iter()
                .map(|(name, desc)| {
                    b.add_resource(
                        format!("{label}.{name}"),
                        Placement::Host,
                        *desc,
                        Stage::Setup,
                    )
                })
                .collect();
            let instance = b.instances.len();
            for (port, v) in inputs.iter().enumerate() {
                for &r in v {
                    uses.entry(r).or_default().push(Use {
                        instance,
                        setup_only: d.setup_only_inputs.contains(&port),
                    });
                }
            }
            let out_view = d.part_view.clone().or_else(|| view.clone());
            if let Some(v) = &out_view {
                for &r in &outputs {
                    views.insert(r, v.clone());
                }
            }
            b.instances.push(Instance {
                label,
                kind: InstanceKind::Node(idx.index()),
                part,
                placement,
                inputs,
                outputs: outputs.clone(),
                scratch,
                host_scratch,
                compute_lane: 0,
                view,
            });
            for (k, r) in outputs.into_iter().enumerate() {
                match part {
                    Some(_) => match wires
                        .entry((idx, k))
                        .or_insert_with(|| Wire::Parts(Vec::new()))
                    {
                        Wire::Parts(v) => v.push(r),
                        Wire::Whole(_) => unreachable!("per-part outputs are parts"),
                    },
                    None => {
                        wires.insert((idx, k), Wire::Whole(r));
                    }
                }
            }
            Ok(())
        };

        for &idx in &prefix {
            instantiate(&mut b, &mut wires, &mut uses, &parts, None, idx, None)?;
        }
        if let Some(&split) = per_part.first() {
            let gn = graph.node(split);
            if devices.is_empty() {
                return Err(plan_err(&gn.name, "no devices to place parts on"));
            }
            let halo = per_part
                .iter()
                .map(|&i| graph.node(i).node.halo())
                .max()
                .unwrap_or(0);
            let alignment = per_part
                .iter()
                .map(|&i| graph.node(i).node.alignment().max(1))
                .fold(1, lcm);
            let (split_devices, split_weights) = match shared {
                Some(sh) => {
                    if sh.local.len() != sh.devices.len() || sh.weights.len() != sh.devices.len() {
                        return Err(plan_err(
                            &gn.name,
                            "a shared split needs a weight and a mapping per device",
                        ));
                    }
                    if let Some(d) = sh
                        .local
                        .iter()
                        .flatten()
                        .find(|d| !devices.iter().any(|i| i.id == **d))
                    {
                        return Err(plan_err(
                            &gn.name,
                            format!("shared split maps to unknown device {d:?}"),
                        ));
                    }
                    (&sh.devices[..], &sh.weights[..])
                }
                None => (devices, weights),
            };
            let s = gn
                .node
                .split(&SplitCtx {
                    devices: split_devices,
                    weights: split_weights,
                    scene,
                    halo,
                    alignment,
                })
                .map_err(|e| plan_err(&gn.name, e))?;
            if s.parts.is_empty() {
                return Err(plan_err(&gn.name, "the split produced no parts"));
            }
            if let Some(p) = s
                .parts
                .iter()
                .find(|p| !split_devices.iter().any(|d| d.id == p.device))
            {
                return Err(plan_err(
                    &gn.name,
                    format!("part placed on unknown device {:?}", p.device),
                ));
            }
            parts = match shared {
                // Ours only, moved onto the local device standing for the shared one.
                Some(sh) => s
                    .parts
                    .into_iter()
                    .filter_map(|p| {
                        let k = split_devices.iter().position(|d| d.id == p.device)?;
                        sh.local[k].map(|device| Part { device, ..p })
                    })
                    .collect(),
                None => s.parts,
            };
            stream_slots = s.stream_slots;
            fallback = s.fallback;
            if parts.is_empty() {
                // Nothing here: every per-part output is an empty list of parts.
                for &idx in &per_part {
                    for k in 0..graph.node(idx).node.outputs().len() {
                        wires.insert((idx, k), Wire::Parts(Vec::new()));
                    }
                }
            }
            for p in 0..parts.len() {
                for &idx in &per_part {
                    instantiate(
                        &mut b,
                        &mut wires,
                        &mut uses,
                        &parts,
                        stream_slots,
                        idx,
                        Some(p),
                    )?;
                }
            }
        }
        for &idx in &suffix {
            instantiate(
                &mut b,
                &mut wires,
                &mut uses,
                &parts,
                stream_slots,
                idx,
                None,
            )?;
        }
        for &idx in per_part.iter().chain(&suffix).chain(&prefix) {
            let n = &graph.node(idx).node;
            if n.is_noop() && !pruned.contains(&graph.node(idx).name) {
                pruned.push(graph.node(idx).name.clone());
            }
        }

        let out = match wires.get(&(graph.output, open_output_port(graph))) {
            Some(Wire::Whole(r)) => *r,
            _ => {
                return Err(plan_err(
                    &graph.node(graph.output).name,
                    "the output is not a whole image",
                ));
            }
        };
        let output = b.reach(out, Placement::Host)?;
        // Setup resources read only during setup (by nodes that say so, or by staging copies
        // of setup data) need not stay resident, unless setup runs every frame.
        let mut setup_only = Vec::new();
        if stream_slots.is_none() {
            for (r, us) in &uses {
                let only = us.iter().all(|u| {
                    u.setup_only
                        || (b.instances[u.instance].kind == InstanceKind::Stage
                            && b.written_in[r.0] == Stage::Setup)
                });
                let read_by_stage_in_frames = us.iter().any(|u| {
                    b.instances[u.instance].kind == InstanceKind::Stage
                        && b.written_in[r.0] == Stage::Frame
                });
                if b.written_in[r.0] == Stage::Setup
                    && only
                    && !read_by_stage_in_frames
                    && *r != output
                {
                    setup_only.push(*r);
                }
            }
            setup_only.sort();
        }
        // The parts of each device take its compute queues in turn (in part order).
        let mut ordinal = vec![0usize; parts.len()];
        let mut seen: HashMap<DeviceId, usize> = HashMap::new();
        for (p, part) in parts.iter().enumerate() {
            let k = seen.entry(part.device).or_insert(0);
            ordinal[p] = *k;
            *k += 1;
        }
        for inst in &mut b.instances {
            if let (Some(p), Placement::Device(d)) = (inst.part, inst.placement) {
                let queues = devices
                    .iter()
                    .find(|i| i.id == d)
                    .map_or(1, |i| i.compute_queues.max(1));
                inst.compute_lane = (ordinal.get(p).copied().unwrap_or(0) % queues as usize) as u8;
            }
        }
        Ok(Plan {
            devices: devices.to_vec(),
            parts,
            instances: b.instances,
            resources: b.resources,
            written_in: b.written_in,
            output,
            pruned,
            stream_slots,
            fallback,
            setup_only,
        })
    }

    pub fn placement_of(&self, r: ResourceId) -> Placement {
        self.resources[r.0].placement
    }

    pub fn device(&self, d: DeviceId) -> Option<&DeviceInfo> {
        self.devices.iter().find(|i| i.id == d)
    }

    /// Bytes of resources on each device, and of those that stay resident after setup.
    pub fn memory_by_device(&self) -> Vec<(DeviceId, u64)> {
        self.devices
            .iter()
            .map(|d| {
                let b = self
                    .resources
                    .iter()
                    .filter(|r| r.placement == Placement::Device(d.id))
                    .map(|r| r.desc.bytes() as u64)
                    .sum();
                (d.id, b)
            })
            .collect()
    }

    /// Bytes each device keeps once setup-only resources are freed.
    pub fn resident_by_device(&self) -> Vec<(DeviceId, u64)> {
        self.devices
            .iter()
            .map(|d| {
                let b = self
                    .resources
                    .iter()
                    .filter(|r| {
                        r.placement == Placement::Device(d.id) && !self.setup_only.contains(&r.id)
                    })
                    .map(|r| r.desc.bytes() as u64)
                    .sum();
                (d.id, b)
            })
            .collect()
    }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}

fn lcm(a: usize, b: usize) -> usize {
    a / gcd(a, b) * b
}

fn open_output_port<N: Node>(graph: &Graph<N>) -> usize {
    let idx = graph.output;
    let used: Vec<usize> = graph
        .graph
        .edges(idx)
        .map(|e| e.weight().from_port)
        .collect();
    (0..graph.node(idx).node.outputs().len())
        .find(|k| !used.contains(k))
        .unwrap_or(0)
}

/// Where a [`PlacementRequest::WithInputs`] node runs: where most of its inputs are, if that
/// is one device holding more of them than anywhere else (the rest are staged to it); on the
/// host otherwise.
fn with_inputs(inputs: impl Iterator<Item = Placement>) -> Placement {
    let mut count: HashMap<Placement, usize> = HashMap::new();
    for p in inputs {
        *count.entry(p).or_default() += 1;
    }
    let most = count.values().copied().max().unwrap_or(0);
    let mut top = count.iter().filter(|(_, n)| **n == most).map(|(p, _)| *p);
    match (top.next(), top.next()) {
        (Some(p @ Placement::Device(_)), None) => p,
        _ => Placement::Host,
    }
}

pub fn resolve_placement(
    req: &PlacementRequest,
    devices: &[DeviceInfo],
) -> Result<Placement, String> {
    match req {
        // Without the inputs at hand: the host, where any input can reach.
        PlacementRequest::Host | PlacementRequest::WithInputs => Ok(Placement::Host),
        PlacementRequest::Device(sel) => select_devices(sel, devices)
            .first()
            .map(|d| Placement::Device(d.id))
            .ok_or_else(|| format!("no device matches {sel:?}")),
    }
}

/// Devices matching a selector, in list order.
pub fn select_devices<'a>(sel: &DeviceSelector, devices: &'a [DeviceInfo]) -> Vec<&'a DeviceInfo> {
    devices
        .iter()
        .filter(|d| match sel {
            DeviceSelector::Index(i) => d.id.0 == *i,
            DeviceSelector::Kind(k) => d.kind == *k,
            DeviceSelector::Name(n) => {
                d.name.to_lowercase().contains(&n.to_lowercase()) || d.label() == *n
            }
        })
        .collect()
}

impl fmt::Display for Plan {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "plan: {} parts, {} instances, {} resources",
            self.parts.len(),
            self.instances.len(),
            self.resources.len()
        )?;
        for (i, p) in self.parts.iter().enumerate() {
            let dev = self.device(p.device).map_or("?".into(), |d| d.label());
            writeln!(f, "  part {i} on {dev}: {}", p.summary)?;
        }
        if !self.pruned.is_empty() {
            writeln!(f, "  pruned (nothing to do): {}", self.pruned.join(", "))?;
        }
        for inst in &self.instances {
            let at = match inst.placement {
                Placement::Host => "host".to_string(),
                Placement::Device(d) => {
                    let dev = self.device(d).map_or("?".into(), |d| d.label());
                    match inst.compute_lane {
                        0 => dev,
                        k => format!("{dev} q{k}"),
                    }
                }
            };
            let ins: Vec<String> = inst
                .inputs
                .iter()
                .flatten()
                .map(|r| self.resources[r.0].label.clone())
                .collect();
            writeln!(
                f,
                "  {:<28} on {:<6} <- [{}]",
                inst.label,
                at,
                ins.join(", ")
            )?;
        }
        if let Some(s) = self.stream_slots {
            writeln!(f, "  streamed: {s} slot(s) per device, setup every frame")?;
        }
        if let Some(why) = &self.fallback {
            writeln!(f, "  fallback: {why}")?;
        }
        let resident = self.resident_by_device();
        for ((d, bytes), (_, kept)) in self.memory_by_device().into_iter().zip(resident) {
            let label = self.device(d).map_or("?".into(), |d| d.label());
            let mib = |b: u64| b as f64 / (1 << 20) as f64;
            writeln!(
                f,
                "  memory on {label}: {:.1} MiB during setup, {:.1} MiB resident",
                mib(bytes),
                mib(kept)
            )?;
        }
        write!(f, "  output: {}", self.resources[self.output.0].label)
    }
}
