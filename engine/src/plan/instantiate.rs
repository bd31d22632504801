//! Instantiating one node, whole or for one part: its inputs from what upstream outputs carry,
//! its placement, its inputs staged to it, its description, then its outputs (in place, in a
//! streaming slot, or new), scratch, and the wires its outputs feed.

use petgraph::stable_graph::NodeIndex;

use super::builder::{Builder, Wire};
use super::describe::describe_instance;
use super::lifetimes::Use;
use super::placement::place_instance;
use super::slots::slot_of;
use super::{DescribeCtx, Instance, InstanceKind, PlanError, plan_err};
use crate::device::Placement;
use crate::graph::Graph;
use crate::mem::ResourceId;
use crate::node::{Describe, Node, RevisedPart, Stage, Vocabulary};

impl<V: Vocabulary> Builder<'_, V> {
    /// Instantiates node `idx` for `part` (or whole): wiring, staging and describing it.
    pub fn instantiate<N: Node<V = V>>(
        &mut self,
        graph: &Graph<N>,
        subject: &V::Subject,
        idx: NodeIndex,
        part: Option<usize>,
    ) -> Result<(), PlanError> {
        if self.pass_through(graph, idx, part)? {
            return Ok(());
        }
        let gn = graph.node(idx);
        let node = &gn.node;
        let label = match part {
            Some(p) => format!("{}[{p}]", gn.name),
            None => gn.name.clone(),
        };
        let raw_inputs = self.upstream(graph, idx, part, &label)?;
        let placement = place_instance(
            &gn.name,
            node.placement(),
            part.map(|p| self.parts[p].device),
            raw_inputs
                .iter()
                .flatten()
                .map(|r| self.resources[r.0].placement),
            self.devices,
        )?;
        // Inputs, staged to where this instance runs.
        let mut inputs = Vec::new();
        for raw in &raw_inputs {
            let mut staged = Vec::new();
            for &r in raw {
                staged.push(self.reach(r, placement)?);
            }
            inputs.push(staged);
        }
        // The part as the first upstream node that changed it left it.
        let revised: Option<RevisedPart<V>> = inputs
            .iter()
            .flatten()
            .find_map(|r| self.revised_parts.get(r).cloned());
        let d = describe_instance(
            node,
            &DescribeCtx {
                label: &label,
                device: placement.device().map(|d| self.device(d)),
                part: part.map(|p| &self.parts[p]),
                revised_part: revised.as_ref(),
                subject,
                inputs: inputs
                    .iter()
                    .map(|v| v.iter().map(|r| self.resources[r.0].desc).collect())
                    .collect(),
                streaming: self.stream_slots.is_some(),
            },
        )?;
        // The slot of a streamed part: its rank among the parts on its device.
        let slot = match (self.stream_slots, part) {
            (Some(s), Some(p)) => Some(slot_of(&self.parts, p, s)),
            _ => None,
        };
        let outputs = self.outputs(
            graph,
            idx,
            &label,
            placement,
            slot,
            &d,
            &raw_inputs,
            &inputs,
        )?;
        let mut scratch = Vec::new();
        for (name, desc) in &d.scratch {
            let label = format!("{label}.{name}");
            scratch.push(match slot {
                Some(s) => {
                    let dev = placement.device().expect("parts are on devices");
                    self.slot_resource(
                        (idx.index(), format!("scratch.{name}"), dev, s),
                        label,
                        placement,
                        *desc,
                        Stage::Setup,
                    )?
                }
                None => self.add_resource(label, placement, *desc, Stage::Setup),
            });
        }
        let host_scratch = d
            .host_scratch
            .iter()
            .map(|(name, desc)| {
                self.add_resource(
                    format!("{label}.{name}"),
                    Placement::Host,
                    *desc,
                    Stage::Setup,
                )
            })
            .collect();
        let instance = self.instances.len();
        for (port, v) in inputs.iter().enumerate() {
            for &r in v {
                self.uses.entry(r).or_default().push(Use {
                    instance,
                    setup_only: d.setup_only_inputs.contains(&port),
                });
            }
        }
        let out_revised = d.revised_part.clone().or_else(|| revised.clone());
        if let Some(v) = &out_revised {
            for &r in &outputs {
                self.revised_parts.insert(r, v.clone());
            }
        }
        self.instances.push(Instance {
            label,
            kind: InstanceKind::Node(idx.index()),
            node_kind: node.kind(),
            part,
            placement,
            inputs,
            outputs: outputs.clone(),
            scratch,
            host_scratch,
            compute_lane: 0,
            revised_part: revised,
            note: d.note,
        });
        for (k, r) in outputs.into_iter().enumerate() {
            match part {
                Some(_) => match self
                    .wires
                    .entry((idx, k))
                    .or_insert_with(|| Wire::Parts(Vec::new()))
                {
                    Wire::Parts(v) => v.push(r),
                    Wire::Whole(_) => unreachable!("per-part outputs are parts"),
                },
                None => {
                    self.wires.insert((idx, k), Wire::Whole(r));
                }
            }
        }
        Ok(())
    }

    /// A pruned no-op (one input and one output of the same kind) passes its input through:
    /// its output wire carries what its input does. Returns whether `idx` is one.
    fn pass_through<N: Node<V = V>>(
        &mut self,
        graph: &Graph<N>,
        idx: NodeIndex,
        part: Option<usize>,
    ) -> Result<bool, PlanError> {
        let gn = graph.node(idx);
        let node = &gn.node;
        let (ins, outs) = (node.inputs(), node.outputs());
        if !(node.is_noop() && ins.len() == 1 && outs.len() == 1 && ins[0].kind == outs[0].kind) {
            return Ok(false);
        }
        let (src, sp) = graph
            .source_of(idx, 0)
            .ok_or_else(|| plan_err(&gn.name, "no input"))?;
        let w = match (&self.wires[&(src, sp)], part) {
            (Wire::Whole(r), _) => Wire::Whole(*r),
            (Wire::Parts(v), Some(p)) => Wire::Parts(vec![v[p]]),
            (Wire::Parts(v), None) => Wire::Parts(v.clone()),
        };
        match (self.wires.get_mut(&(idx, 0)), w) {
            (Some(Wire::Parts(v)), Wire::Parts(mut w)) => v.append(&mut w),
            (_, w) => {
                self.wires.insert((idx, 0), w);
            }
        }
        Ok(true)
    }

    /// What arrives on each input port of `idx`, before staging: a whole resource, this part's
    /// resource, or (for a gather) every part's.
    fn upstream<N: Node<V = V>>(
        &self,
        graph: &Graph<N>,
        idx: NodeIndex,
        part: Option<usize>,
        label: &str,
    ) -> Result<Vec<Vec<ResourceId>>, PlanError> {
        (0..graph.node(idx).node.inputs().len())
            .map(|k| {
                let (src, sp) = graph
                    .source_of(idx, k)
                    .ok_or_else(|| plan_err(label, format!("input {k} not connected")))?;
                Ok(match (&self.wires[&(src, sp)], part) {
                    (Wire::Whole(r), _) => vec![*r],
                    (Wire::Parts(v), Some(p)) => vec![v[p]],
                    (Wire::Parts(v), None) => v.clone(),
                })
            })
            .collect()
    }

    /// The resource each output port writes: an input's own resource when the node works in
    /// place and may, the streaming slot's for setup outputs of a streamed part, else new.
    #[allow(clippy::too_many_arguments)]
    fn outputs<N: Node<V = V>>(
        &mut self,
        graph: &Graph<N>,
        idx: NodeIndex,
        label: &str,
        placement: Placement,
        slot: Option<usize>,
        d: &Describe<V>,
        raw_inputs: &[Vec<ResourceId>],
        inputs: &[Vec<ResourceId>],
    ) -> Result<Vec<ResourceId>, PlanError> {
        let node = &graph.node(idx).node;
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
                    .filter(|e| e.weight().from_port == sp)
                    .count();
                let single = consumers == 1 && raw_inputs[port].first() == Some(&r);
                (single
                    && self.written_in[r.0] == *stage
                    && self.resources[r.0].desc.bytes() >= desc.bytes())
                .then_some(r)
            });
            let r = match (in_place, slot, stage) {
                (Some(r), _, _) => r,
                (None, Some(s), Stage::Setup) => {
                    let dev = placement.device().expect("parts are on devices");
                    self.slot_resource(
                        (idx.index(), format!("out{k}"), dev, s),
                        name,
                        placement,
                        *desc,
                        *stage,
                    )?
                }
                _ => self.add_resource(name, placement, *desc, *stage),
            };
            outputs.push(r);
        }
        Ok(outputs)
    }
}
