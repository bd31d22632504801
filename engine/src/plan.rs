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
    pub scene: &'a Scene,
    /// Descriptions of the resources on each input port (several for a gather port).
    pub inputs: Vec<Vec<MemDesc>>,
}

impl DescribeCtx<'_> {
    pub fn scene<T: 'static>(&self) -> Result<&T, NodeError> {
        downcast(self.scene, "scene")
    }
    pub fn part_info<T: 'static>(&self) -> Result<&T, NodeError> {
        let part = self
            .part
            .ok_or_else(|| NodeError::new(format!("{} is not a per-part instance", self.label)))?;
        part.info
            .downcast_ref::<T>()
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
    pub instances: Vec<Instance>,
    pub resources: Vec<ResourceDecl>,
    /// Which stage writes each resource (indexed by resource id).
    pub written_in: Vec<Stage>,
    /// The frame image, on the host.
    pub output: ResourceId,
    /// Nodes removed because they have nothing to do.
    pub pruned: Vec<String>,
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
        });
        dst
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
        let mut b = Builder {
            devices,
            instances: Vec::new(),
            resources: Vec::new(),
            written_in: Vec::new(),
            staged: HashMap::new(),
        };
        let mut wires: HashMap<(NodeIndex, usize), Wire> = HashMap::new();
        let mut parts: Vec<Part> = Vec::new();
        let mut pruned = Vec::new();

        for &idx in &graph.order {
            let gn = graph.node(idx);
            let node = &gn.node;
            let role = graph.role(idx);

            // Pruned no-ops pass their single input through.
            if node.is_noop()
                && node.inputs().len() == 1
                && node.outputs().len() == 1
                && node.inputs()[0].kind == node.outputs()[0].kind
            {
                let (src, sp) = graph
                    .source_of(idx, 0)
                    .ok_or_else(|| plan_err(&gn.name, "no input"))?;
                let w = match &wires[&(src, sp)] {
                    Wire::Whole(r) => Wire::Whole(*r),
                    Wire::Parts(v) => Wire::Parts(v.clone()),
                };
                wires.insert((idx, 0), w);
                pruned.push(gn.name.clone());
                continue;
            }

            if role == Role::Split {
                if devices.is_empty() {
                    return Err(plan_err(&gn.name, "no devices to place parts on"));
                }
                parts = node
                    .split(&SplitCtx {
                        devices,
                        weights,
                        scene,
                    })
                    .map_err(|e| plan_err(&gn.name, e))?;
                if parts.is_empty() {
                    return Err(plan_err(&gn.name, "the split produced no parts"));
                }
                for p in &parts {
                    if !devices.iter().any(|d| d.id == p.device) {
                        return Err(plan_err(
                            &gn.name,
                            format!("part placed on unknown device {:?}", p.device),
                        ));
                    }
                }
            }

            let per_part = matches!(role, Role::Split | Role::PerPart);
            let placements: Vec<(Option<usize>, Placement)> = if per_part {
                if parts.is_empty() {
                    return Err(plan_err(&gn.name, "a per-part node needs a split upstream"));
                }
                parts
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (Some(i), Placement::Device(p.device)))
                    .collect()
            } else {
                vec![(
                    None,
                    resolve_placement(&node.placement(), devices)
                        .map_err(|e| plan_err(&gn.name, e))?,
                )]
            };

            let mut out_parts: Vec<Vec<ResourceId>> = vec![Vec::new(); node.outputs().len()];
            let mut out_whole: Vec<Option<ResourceId>> = vec![None; node.outputs().len()];
            for (part, placement) in placements {
                let label = match part {
                    Some(p) => format!("{}[{p}]", gn.name),
                    None => gn.name.clone(),
                };
                // Inputs, staged to where this instance runs.
                let mut inputs = Vec::new();
                for k in 0..node.inputs().len() {
                    let (src, sp) = graph
                        .source_of(idx, k)
                        .ok_or_else(|| plan_err(&label, format!("input {k} not connected")))?;
                    let raw: Vec<ResourceId> = match (&wires[&(src, sp)], part) {
                        (Wire::Whole(r), _) => vec![*r],
                        (Wire::Parts(v), Some(p)) => vec![v[p]],
                        (Wire::Parts(v), None) => v.clone(),
                    };
                    let mut staged = Vec::new();
                    for r in raw {
                        staged.push(b.reach(r, placement)?);
                    }
                    inputs.push(staged);
                }
                let device = placement
                    .device()
                    .map(|d| devices.iter().find(|i| i.id == d).expect("device"));
                let ctx = DescribeCtx {
                    label: &label,
                    device,
                    part: part.map(|p| &parts[p]),
                    scene,
                    inputs: inputs
                        .iter()
                        .map(|v| v.iter().map(|r| b.resources[r.0].desc).collect())
                        .collect(),
                };
                let d = node.describe(&ctx).map_err(|e| plan_err(&label, e))?;
                if d.outputs.len() != node.outputs().len() {
                    return Err(plan_err(
                        &label,
                        "describe returned the wrong number of outputs",
                    ));
                }
                let mut outputs = Vec::new();
                for (k, (desc, stage)) in d.outputs.iter().enumerate() {
                    let r = b.add_resource(
                        format!("{label}.{}", node.outputs()[k].name),
                        placement,
                        *desc,
                        *stage,
                    );
                    outputs.push(r);
                    if per_part {
                        out_parts[k].push(r);
                    } else {
                        out_whole[k] = Some(r);
                    }
                }
                let scratch = d
                    .scratch
                    .iter()
                    .map(|(name, desc)| {
                        b.add_resource(format!("{label}.{name}"), placement, *desc, Stage::Setup)
                    })
                    .collect();
                b.instances.push(Instance {
                    label,
                    kind: InstanceKind::Node(idx.index()),
                    part,
                    placement,
                    inputs,
                    outputs,
                    scratch,
                });
            }
            for k in 0..node.outputs().len() {
                let w = if per_part {
                    Wire::Parts(std::mem::take(&mut out_parts[k]))
                } else {
                    Wire::Whole(out_whole[k].expect("output"))
                };
                wires.insert((idx, k), w);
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
        Ok(Plan {
            devices: devices.to_vec(),
            parts,
            instances: b.instances,
            resources: b.resources,
            written_in: b.written_in,
            output,
            pruned,
        })
    }

    pub fn placement_of(&self, r: ResourceId) -> Placement {
        self.resources[r.0].placement
    }

    pub fn device(&self, d: DeviceId) -> Option<&DeviceInfo> {
        self.devices.iter().find(|i| i.id == d)
    }

    /// Bytes of resources on each device.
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

pub fn resolve_placement(
    req: &PlacementRequest,
    devices: &[DeviceInfo],
) -> Result<Placement, String> {
    match req {
        PlacementRequest::Host => Ok(Placement::Host),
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
                Placement::Device(d) => self.device(d).map_or("?".into(), |d| d.label()),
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
        for (d, bytes) in self.memory_by_device() {
            let label = self.device(d).map_or("?".into(), |d| d.label());
            writeln!(
                f,
                "  memory on {label}: {:.1} MiB",
                bytes as f64 / (1 << 20) as f64
            )?;
        }
        write!(f, "  output: {}", self.resources[self.output.0].label)
    }
}
