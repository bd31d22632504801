//! Validated graph + devices -> [`Plan`]: one instance per node (per part for per-part nodes),
//! the resource each output port writes, and explicit host staging wherever data crosses
//! between contexts or between a device and the host.
//!
//! The plan types live here; [`Plan::build_shared`] runs the steps, each in its own file:
//!
//! | step | file |
//! |---|---|
//! | group the nodes: whole nodes before the split, per-part nodes, the rest | `groups.rs` |
//! | decide the parts (the split node, a split shared between processes) | `split.rs` |
//! | instantiate a node, whole or for one part | `instantiate.rs` |
//! | place a whole node (host, a device, or where its inputs are) | `placement.rs` |
//! | describe an instance's outputs and scratch | `describe.rs` |
//! | stage data through the host where it crosses contexts | `staging.rs` |
//! | share resources between streamed parts (slots) | `slots.rs` |
//! | free what only setup reads | `lifetimes.rs` |
//! | give a device's parts its compute queues in turn | `lanes.rs` |
//! | print the plan | `display.rs` |

mod builder;
mod describe;
mod display;
mod groups;
mod instantiate;
mod lanes;
mod lifetimes;
mod placement;
mod slots;
mod split;
mod staging;

use std::fmt;

use petgraph::stable_graph::NodeIndex;
use serde::Serialize;

use crate::device::{DeviceId, DeviceInfo, Placement};
use crate::graph::Graph;
use crate::mem::{MemDesc, ResourceDecl, ResourceId};
use crate::node::{Node, NodeError, Part, Stage, Vocabulary};

use builder::Builder;
use groups::NodeGroups;

pub use crate::node::{RevisedPart, Split};
pub use placement::{resolve_placement, select_devices};

/// What a split node sees when it decides the parts.
pub struct SplitCtx<'a, V: Vocabulary> {
    pub devices: &'a [DeviceInfo],
    /// Relative speed of each device (same order), used to size parts.
    pub weights: &'a [f64],
    pub subject: &'a V::Subject,
    /// The largest halo any per-part node downstream reads.
    pub halo: usize,
    /// Part boundaries must be multiples of this.
    pub alignment: usize,
}

/// What a node sees when it sizes one instance's outputs.
pub struct DescribeCtx<'a, V: Vocabulary> {
    pub label: &'a str,
    pub device: Option<&'a DeviceInfo>,
    pub part: Option<&'a Part<V>>,
    /// The part as upstream nodes left it (see [`crate::node::Describe::revised_part`]).
    pub revised_part: Option<&'a RevisedPart<V>>,
    pub subject: &'a V::Subject,
    /// Descriptions of the resources on each input port (several for a gather port).
    pub inputs: Vec<Vec<MemDesc>>,
    /// The plan streams the parts through a few resident slots per device.
    pub streaming: bool,
}

impl<'a, V: Vocabulary> DescribeCtx<'a, V> {
    /// The part as this instance sees it: as upstream nodes revised it, else the split's.
    pub fn part_info(&self) -> Result<&'a V::Part, NodeError> {
        let part = self
            .part
            .ok_or_else(|| NodeError::new(format!("{} is not a per-part instance", self.label)))?;
        Ok(match self.revised_part {
            Some(v) => &v.0,
            None => &part.info,
        })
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
pub struct Instance<V: Vocabulary> {
    /// `name` for whole nodes, `name[part]` for per-part ones, `stage[...]` for transfers.
    pub label: String,
    pub kind: InstanceKind,
    /// The node's kind as written in RON (`Composite`), or `Stage` for a transfer.
    pub node_kind: &'static str,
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
    pub revised_part: Option<RevisedPart<V>>,
    /// What the node said about how it was set up (see [`crate::node::Describe::note`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl<V: Vocabulary> Instance<V> {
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

/// Node instances, resources and transfers for one graph on one set of devices, with the parts
/// in vocabulary `V`'s terms.
#[derive(Debug)]
pub struct Plan<V: Vocabulary> {
    pub devices: Vec<DeviceInfo>,
    pub parts: Vec<Part<V>>,
    /// Instances in recording order: whole nodes before the split, then every part's chain of
    /// per-part instances (part by part, so a streamed slot is reused in order), then the rest.
    pub instances: Vec<Instance<V>>,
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
    /// Compute queues per device, when the graph's placement sets them (`devices` say so too).
    pub compute_queues: Option<u8>,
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

impl<V: Vocabulary> Plan<V> {
    /// Plans `graph` on `devices` (all of them may receive parts), with `weights` the relative
    /// speed of each device.
    pub fn build<N: Node<V = V>>(
        graph: &Graph<N>,
        devices: &[DeviceInfo],
        weights: &[f64],
        subject: &V::Subject,
    ) -> Result<Plan<V>, PlanError> {
        Plan::build_shared(graph, devices, weights, subject, None)
    }

    /// As [`Plan::build`]; with `shared`, the split is sized over `shared.devices` and only the
    /// parts on devices that map to ours are planned (possibly none: the gather nodes then
    /// see no parts).
    pub fn build_shared<N: Node<V = V>>(
        graph: &Graph<N>,
        devices: &[DeviceInfo],
        weights: &[f64],
        subject: &V::Subject,
        shared: Option<&SharedSplit>,
    ) -> Result<Plan<V>, PlanError> {
        let compute_queues = graph.placement.compute_queues;
        let devices = &lanes::with_compute_queues(devices, compute_queues);
        let groups = NodeGroups::of(graph);
        let mut b = Builder::new(devices);
        for &idx in &groups.prefix {
            b.instantiate(graph, subject, idx, None)?;
        }
        let mut fallback = None;
        if let Some(&split) = groups.per_part.first() {
            let chosen = split::choose_parts(
                graph,
                split,
                &groups.per_part,
                devices,
                weights,
                subject,
                shared,
            )?;
            b.parts = chosen.parts;
            b.stream_slots = chosen.stream_slots;
            fallback = chosen.fallback;
            if b.parts.is_empty() {
                // Nothing here: every per-part output is an empty list of parts.
                b.wire_no_parts(graph, &groups.per_part);
            }
            // Part by part, so a streamed slot is reused in order.
            for p in 0..b.parts.len() {
                for &idx in &groups.per_part {
                    b.instantiate(graph, subject, idx, Some(p))?;
                }
            }
        }
        for &idx in &groups.suffix {
            b.instantiate(graph, subject, idx, None)?;
        }
        let pruned = groups.pruned(graph);
        let output = b.output_on_host(graph)?;
        // Setup runs every frame when streaming: then everything stays.
        let setup_only = match b.stream_slots {
            None => lifetimes::setup_only(&b.uses, &b.instances, &b.written_in, output),
            Some(_) => Vec::new(),
        };
        lanes::assign_compute_lanes(&b.parts, devices, &mut b.instances);
        Ok(Plan {
            devices: devices.to_vec(),
            parts: b.parts,
            instances: b.instances,
            resources: b.resources,
            written_in: b.written_in,
            output,
            pruned,
            stream_slots: b.stream_slots,
            fallback,
            setup_only,
            compute_queues,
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
