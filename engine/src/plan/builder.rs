//! The state of a plan under construction: instances and resources in the order they are made,
//! what each node output carries, and who reads each resource. The steps in the sibling files
//! add to it; [`Plan::build_shared`](super::Plan::build_shared) turns it into the plan.

use std::collections::HashMap;

use petgraph::stable_graph::NodeIndex;

use super::lifetimes::Use;
use super::slots::SlotKey;
use super::{Instance, PlanError, plan_err};
use crate::device::{ContextId, DeviceId, DeviceInfo, Placement};
use crate::graph::Graph;
use crate::mem::{MemDesc, ResourceDecl, ResourceId};
use crate::node::{Node, Part, RevisedPart, Stage, Vocabulary};

/// What one node output carries: a resource, or one per part (for per-part nodes, in part
/// order; empty where this process holds no parts).
#[derive(Clone, Debug, PartialEq, Eq)]
pub(super) enum Wire {
    Whole(ResourceId),
    Parts(Vec<ResourceId>),
}

pub(super) struct Builder<'a, V: Vocabulary> {
    pub devices: &'a [DeviceInfo],
    pub instances: Vec<Instance<V>>,
    pub resources: Vec<ResourceDecl>,
    /// Which stage writes each resource (indexed by resource id).
    pub written_in: Vec<Stage>,
    /// Copies made by staging, memoised so a fan-out stages once (see `reach`).
    pub staged: HashMap<(ResourceId, Placement), ResourceId>,
    /// Streaming: the resource each slot key shares between parts (see `slot_resource`).
    pub slots: HashMap<SlotKey, ResourceId>,
    /// What each (node, output port) carries.
    pub wires: HashMap<(NodeIndex, usize), Wire>,
    /// Who reads each resource.
    pub uses: HashMap<ResourceId, Vec<Use>>,
    /// The part as the node that last changed it left it, by the resources that node wrote.
    pub revised_parts: HashMap<ResourceId, RevisedPart<V>>,
    /// Decided by the split; empty before it (and for whole nodes before it).
    pub parts: Vec<Part<V>>,
    /// Streaming: resident slots per device.
    pub stream_slots: Option<usize>,
}

impl<'a, V: Vocabulary> Builder<'a, V> {
    pub fn new(devices: &'a [DeviceInfo]) -> Builder<'a, V> {
        Builder {
            devices,
            instances: Vec::new(),
            resources: Vec::new(),
            written_in: Vec::new(),
            staged: HashMap::new(),
            slots: HashMap::new(),
            wires: HashMap::new(),
            uses: HashMap::new(),
            revised_parts: HashMap::new(),
            parts: Vec::new(),
            stream_slots: None,
        }
    }

    pub fn device(&self, d: DeviceId) -> &'a DeviceInfo {
        self.devices
            .iter()
            .find(|i| i.id == d)
            .expect("planned device")
    }

    pub fn context(&self, p: Placement) -> Option<ContextId> {
        p.device().map(|d| self.device(d).context)
    }

    pub fn add_resource(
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

    /// With no parts in this process, every per-part output is an empty list of parts.
    pub fn wire_no_parts<N: Node<V = V>>(&mut self, graph: &Graph<N>, per_part: &[NodeIndex]) {
        for &idx in per_part {
            for k in 0..graph.node(idx).node.outputs().len() {
                self.wires.insert((idx, k), Wire::Parts(Vec::new()));
            }
        }
    }

    /// The frame: the graph's open output, which must be a whole image, staged to the host.
    pub fn output_on_host<N: Node<V = V>>(
        &mut self,
        graph: &Graph<N>,
    ) -> Result<ResourceId, PlanError> {
        let out = match self.wires.get(&(graph.output, open_output_port(graph))) {
            Some(Wire::Whole(r)) => *r,
            _ => {
                return Err(plan_err(
                    &graph.node(graph.output).name,
                    "the output is not a whole image",
                ));
            }
        };
        self.reach(out, Placement::Host)
    }
}

/// The output port of the graph's output node that no edge takes (the frame).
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
