//! Recording: each instance states its commands for a stage. Per-frame metadata (how many
//! bytes of a resource are valid, and what they mean: a value of the vocabulary's
//! [`Vocabulary::Meta`], such as a tile's detector rectangle) flows along with the resources so
//! transfers move only what was written.

use std::collections::HashMap;
use std::sync::Arc;

use crate::command::{Command, HostBytes, Launch, Op};
use crate::device::{DeviceInfo, Placement};
use crate::graph::Graph;
use crate::kernel::{Arg, Defines, KernelDef};
use crate::mem::{MemDesc, ResourceId};
use crate::node::{Node, NodeError, Stage, SubjectOf, ViewOf, Vocabulary};
use crate::plan::{InstanceKind, Plan};

/// What a recording said about one resource.
pub struct ResMeta<V: Vocabulary> {
    pub valid_bytes: usize,
    pub value: Option<Arc<V::Meta>>,
}

// By hand: derived, they would ask `V::Meta: Clone`; the value is shared.
impl<V: Vocabulary> Clone for ResMeta<V> {
    fn clone(&self) -> Self {
        ResMeta {
            valid_bytes: self.valid_bytes,
            value: self.value.clone(),
        }
    }
}

/// Metadata per resource for one recording; setup metadata carries into every frame.
pub struct MetaMap<V: Vocabulary> {
    map: HashMap<ResourceId, ResMeta<V>>,
}

impl<V: Vocabulary> Clone for MetaMap<V> {
    fn clone(&self) -> Self {
        MetaMap {
            map: self.map.clone(),
        }
    }
}

impl<V: Vocabulary> Default for MetaMap<V> {
    fn default() -> Self {
        MetaMap {
            map: HashMap::new(),
        }
    }
}

impl<V: Vocabulary> MetaMap<V> {
    pub fn get(&self, r: ResourceId) -> Option<&ResMeta<V>> {
        self.map.get(&r)
    }
    fn set(&mut self, r: ResourceId, valid_bytes: usize, value: V::Meta) {
        let value = Some(Arc::new(value));
        self.map.insert(r, ResMeta { valid_bytes, value });
    }
    fn value(&self, r: ResourceId) -> Option<&V::Meta> {
        self.map.get(&r)?.value.as_deref()
    }
}

pub struct RecordCtx<'a, V: Vocabulary> {
    plan: &'a Plan<V>,
    instance: usize,
    subject: &'a V::Subject,
    /// None while recording setup.
    view: Option<&'a V::View>,
    commands: &'a mut Vec<Command>,
    meta: &'a mut MetaMap<V>,
}

impl<'a, V: Vocabulary> RecordCtx<'a, V> {
    fn inst(&self) -> &'a crate::plan::Instance<V> {
        &self.plan.instances[self.instance]
    }
    pub fn label(&self) -> &'a str {
        &self.inst().label
    }
    pub fn placement(&self) -> Placement {
        self.inst().placement
    }
    pub fn device(&self) -> Option<&'a DeviceInfo> {
        self.inst()
            .placement
            .device()
            .and_then(|d| self.plan.device(d))
    }
    pub fn part_index(&self) -> Option<usize> {
        self.inst().part
    }
    /// The part as this instance sees it (see [`crate::plan::DescribeCtx::part_info`]).
    pub fn part_info(&self) -> Result<&'a V::Part, NodeError> {
        part_info(self.plan, self.instance)
    }
    /// What the session was loaded with.
    pub fn subject(&self) -> &'a V::Subject {
        self.subject
    }
    /// The view this frame renders; an error while recording setup, which has none.
    pub fn view(&self) -> Result<&'a V::View, NodeError> {
        self.view.ok_or_else(|| {
            NodeError::new(format!(
                "{}: setup has no view (only frames do)",
                self.label()
            ))
        })
    }
    pub fn input(&self, port: usize) -> ResourceId {
        self.inst().inputs[port][0]
    }
    pub fn inputs(&self, port: usize) -> &'a [ResourceId] {
        &self.inst().inputs[port]
    }
    pub fn output(&self, port: usize) -> ResourceId {
        self.inst().outputs[port]
    }
    pub fn scratch(&self, i: usize) -> ResourceId {
        self.inst().scratch[i]
    }
    pub fn host_scratch(&self, i: usize) -> ResourceId {
        self.inst().host_scratch[i]
    }
    /// Whether output 0 is input `port`'s own resource (the node works in place).
    pub fn in_place(&self, port: usize) -> bool {
        self.inst().outputs.first() == self.inst().inputs.get(port).and_then(|v| v.first())
    }
    /// Whether parts are streamed (setup runs every frame, resources are shared by slots).
    pub fn streaming(&self) -> bool {
        self.plan.stream_slots.is_some()
    }
    pub fn desc(&self, r: ResourceId) -> MemDesc {
        self.plan.resources[r.0].desc
    }

    fn push(&mut self, op: Op) {
        let label = self.label().to_string();
        let placement = self.placement();
        let lane = self.inst().compute_lane;
        self.commands.push(Command {
            label,
            instance: self.instance,
            placement,
            lane,
            op,
        });
    }

    pub fn launch(
        &mut self,
        kernel: &'static KernelDef,
        defines: Defines,
        args: Vec<Arg>,
        global: [usize; 3],
        local: Option<[usize; 3]>,
    ) {
        self.push(Op::Launch(Launch {
            kernel,
            defines,
            args,
            global,
            local,
        }));
    }
    /// Whether [`AfterFrameCtx::host_copy`] will see `r` as this instance wrote it: the plan
    /// copies it to the host and no other instance writes it.
    pub fn has_host_copy(&self, r: ResourceId) -> bool {
        !written_by_others(self.plan, self.instance, r) && host_stage(self.plan, r).is_some()
    }
    /// Whether an instance other than this one writes `r` (in place, after it).
    pub fn written_by_others(&self, r: ResourceId) -> bool {
        written_by_others(self.plan, self.instance, r)
    }
    pub fn upload(&mut self, dst: ResourceId, data: HostBytes) {
        self.push(Op::Upload { dst, data });
    }
    pub fn copy(&mut self, src: ResourceId, dst: ResourceId, bytes: usize) {
        self.push(Op::Copy { src, dst, bytes });
    }

    /// Says what `r` holds this frame: how many leading bytes are valid (0: nothing, so
    /// transfers and consumers skip it) and a value downstream nodes can read.
    pub fn set_meta(&mut self, r: ResourceId, valid_bytes: usize, value: impl Into<V::Meta>) {
        self.meta.set(r, valid_bytes, value.into());
    }
    /// What the recording said about `r` so far (its producer, upstream of this instance).
    pub fn meta(&self, r: ResourceId) -> Option<&V::Meta> {
        self.meta.value(r)
    }
    /// Valid bytes of `r`: as set by its producer, else the whole resource.
    pub fn valid_bytes(&self, r: ResourceId) -> usize {
        self.meta
            .map
            .get(&r)
            .map_or_else(|| self.desc(r).bytes(), |m| m.valid_bytes)
    }
}

/// The part as instance `i` sees it: as an upstream node revised it, else the split's.
fn part_info<V: Vocabulary>(plan: &Plan<V>, i: usize) -> Result<&V::Part, NodeError> {
    let inst = &plan.instances[i];
    let p = inst
        .part
        .ok_or_else(|| NodeError::new(format!("{} is not per-part", inst.label)))?;
    Ok(match &inst.revised_part {
        Some(v) => &v.0,
        None => &plan.parts[p].info,
    })
}

/// Which commands to record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pass {
    Setup,
    Frame,
    /// Setup then frame, instance by instance: a streamed part is set up right before it is
    /// rendered, so the slot it shares is reused in order.
    Streamed,
}

/// What a pass recorded: its commands, and the metadata they leave.
pub type Recorded<V> = (Vec<Command>, MetaMap<V>);

/// Records every instance's commands for `pass`, in plan order (a topological order).
pub fn record<N: Node>(
    graph: &Graph<N>,
    plan: &Plan<N::V>,
    pass: Pass,
    subject: &SubjectOf<N>,
    view: Option<&ViewOf<N>>,
    base: &MetaMap<N::V>,
) -> Result<Recorded<N::V>, (String, NodeError)> {
    let mut commands = Vec::new();
    let mut meta = base.clone();
    let stages: &[Stage] = match pass {
        Pass::Setup => &[Stage::Setup],
        Pass::Frame => &[Stage::Frame],
        Pass::Streamed => &[Stage::Setup, Stage::Frame],
    };
    for (i, inst) in plan.instances.iter().enumerate() {
        for &stage in stages {
            match inst.kind {
                InstanceKind::Node(n) => {
                    let node = &graph.node(petgraph::stable_graph::NodeIndex::new(n)).node;
                    let mut ctx = RecordCtx::<N::V> {
                        plan,
                        instance: i,
                        subject,
                        view,
                        commands: &mut commands,
                        meta: &mut meta,
                    };
                    let r = match stage {
                        Stage::Setup => node.record_setup(&mut ctx),
                        Stage::Frame => node.record_frame(&mut ctx),
                    };
                    r.map_err(|e| (inst.label.clone(), e))?;
                }
                InstanceKind::Stage => {
                    let (src, dst) = (inst.inputs[0][0], inst.outputs[0]);
                    if plan.written_in[src.0] != stage {
                        continue;
                    }
                    let src_meta = meta.map.get(&src).cloned();
                    let bytes = src_meta
                        .as_ref()
                        .map_or(plan.resources[src.0].desc.bytes(), |m| m.valid_bytes);
                    if bytes > 0 {
                        commands.push(Command {
                            label: inst.label.clone(),
                            instance: i,
                            placement: inst.placement,
                            lane: inst.compute_lane,
                            op: Op::Copy { src, dst, bytes },
                        });
                    }
                    if let Some(m) = src_meta {
                        meta.map.insert(dst, m);
                    }
                }
            }
        }
    }
    Ok((commands, meta))
}

/// What a node sees in [`Node::after_setup`]: its instance, the host resources setup wrote,
/// and the setup metadata it may extend.
pub struct AfterSetupCtx<'a, V: Vocabulary> {
    pub(crate) plan: &'a Plan<V>,
    pub(crate) instance: usize,
    pub(crate) read: &'a dyn Fn(ResourceId) -> Option<Vec<u8>>,
    pub(crate) meta: &'a mut MetaMap<V>,
}

impl<V: Vocabulary> AfterSetupCtx<'_, V> {
    fn inst(&self) -> &crate::plan::Instance<V> {
        &self.plan.instances[self.instance]
    }
    pub fn label(&self) -> &str {
        &self.inst().label
    }
    pub fn part_info(&self) -> Result<&V::Part, NodeError> {
        part_info(self.plan, self.instance)
    }
    pub fn input(&self, port: usize) -> ResourceId {
        self.inst().inputs[port][0]
    }
    pub fn output(&self, port: usize) -> ResourceId {
        self.inst().outputs[port]
    }
    pub fn scratch(&self, i: usize) -> ResourceId {
        self.inst().scratch[i]
    }
    /// The bytes setup left in host scratch `i`.
    pub fn read_host_scratch(&self, i: usize) -> Result<Vec<u8>, NodeError> {
        let r = self.inst().host_scratch[i];
        (self.read)(r).ok_or_else(|| {
            NodeError::new(format!(
                "{}: host scratch {i} is not readable",
                self.label()
            ))
        })
    }
    /// As [`RecordCtx::set_meta`], for every frame.
    pub fn set_meta(&mut self, r: ResourceId, valid_bytes: usize, value: impl Into<V::Meta>) {
        self.meta.set(r, valid_bytes, value.into());
    }
}

/// Whether an instance other than `me` (a stage aside) writes `r`.
fn written_by_others<V: Vocabulary>(plan: &Plan<V>, me: usize, r: ResourceId) -> bool {
    plan.instances
        .iter()
        .enumerate()
        .any(|(i, inst)| i != me && inst.kind != InstanceKind::Stage && inst.outputs.contains(&r))
}

/// The stage instance that copies `r` to the host each frame, if the plan has one.
fn host_stage<V: Vocabulary>(plan: &Plan<V>, r: ResourceId) -> Option<&crate::plan::Instance<V>> {
    plan.instances.iter().find(|inst| {
        inst.kind == InstanceKind::Stage
            && inst.inputs[0][0] == r
            && plan.placement_of(inst.outputs[0]) == Placement::Host
    })
}

/// Calls the closure with the bytes of a host resource; false when it is not on the host.
pub(crate) type ReadHost<'a> = dyn Fn(ResourceId, &mut dyn FnMut(&[u8])) -> bool + 'a;

/// What a node sees in [`Node::after_frame`]: its instance, the frame's metadata, and the host
/// memory the frame wrote.
pub struct AfterFrameCtx<'a, V: Vocabulary> {
    pub(crate) plan: &'a Plan<V>,
    pub(crate) instance: usize,
    pub(crate) read: &'a ReadHost<'a>,
    pub(crate) meta: &'a MetaMap<V>,
}

impl<V: Vocabulary> AfterFrameCtx<'_, V> {
    fn inst(&self) -> &crate::plan::Instance<V> {
        &self.plan.instances[self.instance]
    }
    pub fn label(&self) -> &str {
        &self.inst().label
    }
    pub fn device(&self) -> Option<&DeviceInfo> {
        self.inst()
            .placement
            .device()
            .and_then(|d| self.plan.device(d))
    }
    pub fn part_info(&self) -> Result<&V::Part, NodeError> {
        part_info(self.plan, self.instance)
    }
    pub fn output(&self, port: usize) -> ResourceId {
        self.inst().outputs[port]
    }
    pub fn scratch(&self, i: usize) -> ResourceId {
        self.inst().scratch[i]
    }
    pub fn host_scratch(&self, i: usize) -> ResourceId {
        self.inst().host_scratch[i]
    }
    /// Whether parts are streamed (no setup results are kept).
    pub fn streaming(&self) -> bool {
        self.plan.stream_slots.is_some()
    }
    /// Calls `f` with the bytes of host resource `r` (this instance's host scratch, say) as
    /// the frame left them; None when `r` is not on the host.
    pub fn read_host<T>(&self, r: ResourceId, f: impl FnOnce(&[u8]) -> T) -> Option<T> {
        let mut f = Some(f);
        let mut out = None;
        (self.read)(r, &mut |bytes| {
            if let Some(f) = f.take() {
                out = Some(f(bytes));
            }
        });
        out
    }
    /// What the frame's recording said about `r`.
    pub fn meta(&self, r: ResourceId) -> Option<&V::Meta> {
        self.meta.value(r)
    }
    pub fn valid_bytes(&self, r: ResourceId) -> usize {
        self.meta
            .map
            .get(&r)
            .map_or_else(|| self.plan.resources[r.0].desc.bytes(), |m| m.valid_bytes)
    }

    /// Calls `f` with this frame's host copy of `r` as this instance wrote it: when the plan
    /// stages `r` to the host, no other instance writes `r` (a node working in place would),
    /// and the frame copied it. None otherwise.
    pub fn host_copy<T>(&self, r: ResourceId, f: impl FnOnce(&[u8]) -> T) -> Option<T> {
        if written_by_others(self.plan, self.instance, r) || self.valid_bytes(r) == 0 {
            return None;
        }
        let copy = host_stage(self.plan, r)?;
        self.read_host(copy.outputs[0], f)
    }
}
