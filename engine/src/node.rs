//! The node trait: what a pipeline vocabulary implements. Small on purpose (see Bevy's
//! render graph): typed ports, parameter checks, a plan-time `describe`, and `record` steps that
//! state commands. Deciding dependencies and queues is the engine's job, never the node's.
//!
//! A [`Vocabulary`] names the types its nodes share with the caller and with each other (as
//! wgpu-hal's `Api` names a backend's types): the subject, the view, what a part carries and
//! what a node says about a resource it wrote. The engine carries them without looking inside,
//! so it stays generic and the nodes read concrete types, with no downcasts.

use std::fmt;

use serde::Serialize;

use crate::device::DeviceKind;
use crate::mem::MemDesc;
use crate::plan::{DescribeCtx, SplitCtx};
use crate::record::RecordCtx;

/// The resources that flow along edges. Bricks and tiles exist once per part (the engine
/// instantiates their nodes per part); volumes and images exist once.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum PortKind {
    Volume,
    Brick,
    Tile,
    Image,
}

impl PortKind {
    pub fn per_part(self) -> bool {
        matches!(self, PortKind::Brick | PortKind::Tile)
    }
}

impl fmt::Display for PortKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self, f)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Port {
    pub name: &'static str,
    pub kind: PortKind,
}

pub const fn port(name: &'static str, kind: PortKind) -> Port {
    Port { name, kind }
}

/// How a node is instantiated, derived from its ports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Role {
    /// Whole in, parts out: decides the parts (one instance per part).
    Split,
    /// Parts in, parts out: one instance per part, on the part's device.
    PerPart,
    /// Parts in, whole out: one instance that receives every part.
    Gather,
    /// Whole in, whole out: one instance.
    Whole,
}

pub fn role_of(inputs: &[Port], outputs: &[Port]) -> Role {
    let part_in = inputs.iter().any(|p| p.kind.per_part());
    let part_out = outputs.iter().any(|p| p.kind.per_part());
    match (part_in, part_out) {
        (false, true) => Role::Split,
        (true, true) => Role::PerPart,
        (true, false) => Role::Gather,
        (false, false) => Role::Whole,
    }
}

/// When a resource is written: once when the subject is loaded (resident across frames) or
/// every frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub enum Stage {
    Setup,
    Frame,
}

/// Where a whole-image node asks to run. Per-part nodes always run on their part's device.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub enum PlacementRequest {
    Host,
    Device(DeviceSelector),
    /// Where the inputs are: on the device that holds more of them than anywhere else (the
    /// others are staged to it), else on the host. A node that combines what the devices made
    /// then runs where most of it is, and one result crosses to the host instead of every input.
    WithInputs,
}

/// Chooses a device by index in the device list, by type, or by a substring of its name.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
pub enum DeviceSelector {
    Index(usize),
    Kind(DeviceKind),
    Name(String),
}

/// A parameter problem found by [`Node::check`]; the engine adds file:line:col.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamProblem {
    pub field: &'static str,
    pub message: String,
}

/// An error a node raises while planning or recording.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct NodeError(pub String);

impl NodeError {
    pub fn new(msg: impl Into<String>) -> NodeError {
        NodeError(msg.into())
    }
}

/// One part chosen by a split node: the device it lives on and what the vocabulary needs to
/// know about it (for a DRR, the brick's voxel range).
#[derive(Clone)]
pub struct Part<V: Vocabulary> {
    pub device: crate::device::DeviceId,
    pub info: V::Part,
    /// Human-readable summary for plans and traces.
    pub summary: String,
}

impl<V: Vocabulary> fmt::Debug for Part<V> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Part({:?}, {})", self.device, self.summary)
    }
}

/// What `describe` returns: a memory description for each output port, and private scratch
/// resources the node needs (for example a 3D image copy of a brick).
#[derive(Clone, Debug)]
pub struct Describe<V: Vocabulary> {
    pub outputs: Vec<(MemDesc, Stage)>,
    /// Scratch on the instance's device, written during setup.
    pub scratch: Vec<(&'static str, MemDesc)>,
    /// Scratch on the host, for results the node reads back in [`Node::after_setup`].
    pub host_scratch: Vec<(&'static str, MemDesc)>,
    /// Output 0 may reuse the resource of this input port (the node then works in place),
    /// when nothing else reads that resource.
    pub in_place: Option<usize>,
    /// Input ports read only while setting up: once setup is done their resources can be
    /// freed if no other instance needs them.
    pub setup_only_inputs: Vec<usize>,
    /// What this part looks like to the nodes downstream, when this node changes it (for
    /// example a brick resampled onto a coarser grid).
    pub revised_part: Option<RevisedPart<V>>,
    /// How this instance departs from its node's defaults (settings a user chose), printed
    /// beside it in the plan.
    pub note: Option<String>,
}

// By hand: a derived Default would ask `V: Default` of the vocabulary.
impl<V: Vocabulary> Default for Describe<V> {
    fn default() -> Self {
        Describe {
            outputs: Vec::new(),
            scratch: Vec::new(),
            host_scratch: Vec::new(),
            in_place: None,
            setup_only_inputs: Vec::new(),
            revised_part: None,
            note: None,
        }
    }
}

/// A part as the nodes downstream of the node that changed it see it: replaces
/// [`Part::info`] for them (for example a brick resampled onto a coarser grid).
#[derive(Clone, Debug)]
pub struct RevisedPart<V: Vocabulary>(pub V::Part);

/// What a split node decides: the parts, and whether the volume is streamed (each device
/// holding `slots` parts at a time, uploading, rendering and releasing them in turn each frame)
/// because it does not fit.
#[derive(Clone, Debug)]
pub struct Split<V: Vocabulary> {
    pub parts: Vec<Part<V>>,
    pub stream_slots: Option<usize>,
    /// Why the parts depart from the layout the node was asked for (for example bricks that
    /// did not fit and fell back to another layout), so the app can be warned.
    pub fallback: Option<String>,
}

/// The types a family of nodes shares with the code that runs them. The vocabulary itself is
/// a marker (`struct Drr;`); it is `Clone + Debug` only so that the engine's types generic over
/// it (`Plan<V>`, `Part<V>`) can derive theirs, as wgpu-hal asks of its `Api`.
pub trait Vocabulary: Clone + fmt::Debug + Send + Sync + 'static {
    /// What a session is loaded with, fixed for its life: every instance reads it while the
    /// plan is built and while it records (for a DRR, the volume and the largest detector).
    type Subject: Send + Sync + 'static;
    /// What one frame is rendered for, handed to that frame's recording (for a DRR, the
    /// projection and the volume's pose). Setup has none.
    type View: Send + Sync + 'static;
    /// What a split node says about each part it decides, and what per-part instances read
    /// back (for a DRR, the brick and its grid). A node may revise it for the nodes downstream
    /// ([`Describe::revised_part`]).
    type Part: Clone + fmt::Debug + Send + Sync + 'static;
    /// What a node says about a resource it wrote, read by the nodes downstream and, for the
    /// output, by the caller in [`Frame::output_meta`](crate::Frame::output_meta) (for a DRR,
    /// an enum: an image's shape, a tile's rectangle...). Shared, not copied, frame to frame.
    type Meta: Send + Sync + 'static;
}

/// A vocabulary with nothing to share (tests, nodes that need no subject or view).
impl Vocabulary for () {
    type Subject = ();
    type View = ();
    type Part = ();
    type Meta = ();
}

/// The subject of node `N`'s vocabulary.
pub type SubjectOf<N> = <<N as Node>::V as Vocabulary>::Subject;
/// The view of node `N`'s vocabulary.
pub type ViewOf<N> = <<N as Node>::V as Vocabulary>::View;
/// What a part carries in node `N`'s vocabulary.
pub type PartOf<N> = <<N as Node>::V as Vocabulary>::Part;
/// The resource metadata of node `N`'s vocabulary.
pub type MetaOf<N> = <<N as Node>::V as Vocabulary>::Meta;

pub trait Node: Send + Sync + 'static {
    /// The vocabulary this node belongs to: what its subject and views are.
    type V: Vocabulary;

    /// The node's kind as written in RON, e.g. `RayMarch`.
    fn kind(&self) -> &'static str;
    fn inputs(&self) -> &'static [Port];
    fn outputs(&self) -> &'static [Port];

    /// Out-of-range or contradictory parameters; all are reported together.
    fn check(&self) -> Vec<ParamProblem> {
        Vec::new()
    }

    /// A node with nothing to do (a filter with no operations) is pruned from the plan and
    /// its single input flows straight to its single output.
    fn is_noop(&self) -> bool {
        false
    }

    /// Where a whole or gather node runs.
    fn placement(&self) -> PlacementRequest {
        PlacementRequest::Host
    }

    /// How far beyond its part a per-part node reads (in the part's index units): the split
    /// gives every part at least the largest halo of the nodes downstream.
    fn halo(&self) -> usize {
        0
    }

    /// Part boundaries must fall on multiples of this (for example a downsampling factor).
    fn alignment(&self) -> usize {
        1
    }

    /// Split nodes decide the parts.
    fn split(&self, _ctx: &SplitCtx<'_, Self::V>) -> Result<Split<Self::V>, NodeError> {
        Err(NodeError::new(format!(
            "{} is not a split node",
            self.kind()
        )))
    }

    /// Sizes the outputs (and scratch) of one instance.
    fn describe(&self, ctx: &DescribeCtx<'_, Self::V>) -> Result<Describe<Self::V>, NodeError>;

    /// Commands run once when the subject is loaded (uploads, pre-filters).
    fn record_setup(&self, _ctx: &mut RecordCtx<'_, Self::V>) -> Result<(), NodeError> {
        Ok(())
    }

    /// Commands run every frame.
    fn record_frame(&self, _ctx: &mut RecordCtx<'_, Self::V>) -> Result<(), NodeError> {
        Ok(())
    }

    /// Runs on the host once setup has completed, with the node's host scratch readable: the
    /// place to learn what setup found (for example that a brick is empty) and say it as
    /// metadata for the frames.
    fn after_setup(
        &self,
        _ctx: &mut crate::record::AfterSetupCtx<'_, Self::V>,
    ) -> Result<(), NodeError> {
        Ok(())
    }

    /// Runs on the host once a frame has completed: the place to check what the frame produced
    /// (for example that a tile is not silently zero). An error fails the frame.
    fn after_frame(
        &self,
        _ctx: &crate::record::AfterFrameCtx<'_, Self::V>,
    ) -> Result<(), NodeError> {
        Ok(())
    }
}
