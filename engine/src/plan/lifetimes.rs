//! Resource lifetimes: what only setup reads (by nodes that say so, or by staging copies of
//! setup data) need not stay resident once setup is done.

use std::collections::HashMap;

use super::{Instance, InstanceKind};
use crate::mem::ResourceId;
use crate::node::{Stage, Vocabulary};

/// One read of a resource: by which instance, and whether that node reads it only during
/// setup (see [`crate::node::Describe::setup_only_inputs`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Use {
    pub instance: usize,
    pub setup_only: bool,
}

/// The resources written in setup that every reader reads only during setup (a staging copy of
/// setup data counts as such), except the frame's `output`; sorted. Only for plans whose setup
/// runs once (not streamed).
pub(super) fn setup_only<V: Vocabulary>(
    uses: &HashMap<ResourceId, Vec<Use>>,
    instances: &[Instance<V>],
    written_in: &[Stage],
    output: ResourceId,
) -> Vec<ResourceId> {
    let is_stage = |u: &Use| instances[u.instance].kind == InstanceKind::Stage;
    let mut out: Vec<ResourceId> = uses
        .iter()
        .filter(|(r, us)| {
            let setup = written_in[r.0] == Stage::Setup;
            let only = us.iter().all(|u| u.setup_only || is_stage(u));
            setup && only && **r != output
        })
        .map(|(r, _)| *r)
        .collect();
    out.sort();
    out
}
