//! Describing an instance: the node sizes its outputs and scratch from what arrives on its
//! inputs, its device and its part (as upstream nodes left it).

use super::{DescribeCtx, PlanError, plan_err};
use crate::node::{Describe, Node};

/// `node.describe(ctx)`, checked to describe every output port.
pub(super) fn describe_instance<N: Node>(
    node: &N,
    ctx: &DescribeCtx<'_, N::V>,
) -> Result<Describe<N::V>, PlanError> {
    let d = node.describe(ctx).map_err(|e| plan_err(ctx.label, e))?;
    if d.outputs.len() != node.outputs().len() {
        return Err(plan_err(
            ctx.label,
            "describe returned the wrong number of outputs",
        ));
    }
    Ok(d)
}
