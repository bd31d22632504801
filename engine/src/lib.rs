//! drr-engine: generic dataflow on OpenCL. It knows graphs, parts, resources, commands, queues
//! and events; it knows nothing of X-rays.
//!
//! The chain, each stage a plain value you can print and test:
//! RON file -> [`Graph`] (validated) -> [`Plan`] (instances per part, transfers) ->
//! [`Schedule`] (commands with wait lists; pure) -> [`Executor`]/[`Session`] run -> [`Frame`].
//!
//! What the nodes share with the caller and with each other (subject, view, part, metadata) is
//! typed by their [`Vocabulary`]; the types that carry it are generic over it (`Plan<V>`,
//! `Frame<V>`), so nothing is downcast at the boundary.

pub mod backend;
pub mod command;
pub mod device;
pub mod exec;
pub mod graph;
pub mod kernel;
pub mod mem;
pub mod node;
pub mod plan;
pub mod record;
pub mod schedule;
pub mod source_map;
pub mod trace;

pub use backend::{Backend, BackendError, BuildObserver, BuildRecord, DeviceTiming};
pub use command::{Command, HostBytes, Op};
pub use device::{ContextId, DeviceId, DeviceInfo, DeviceKind, Lane, Placement, Queue};
pub use exec::{CommandRecord, Executor, Frame, RunError, Session};
pub use graph::{Graph, GraphError, Problem};
pub use kernel::{Arg, CpuLaunch, KernelDef, ProgramSource};
pub use mem::{HostBuf, ImageFormat, MemDesc, ResourceId};
pub use node::{
    Describe, DeviceSelector, MetaOf, Node, NodeError, ParamProblem, Part, PartOf,
    PlacementRequest, Port, PortKind, RevisedPart, Role, Stage, SubjectOf, ViewOf, Vocabulary,
    port,
};
pub use plan::{DescribeCtx, Plan, PlanError, SharedSplit, SplitCtx};
pub use record::RecordCtx;
pub use schedule::{Schedule, Wait};
pub use source_map::Position;
pub use trace::{Profile, Trace, TraceError, TraceEvent, profile};
