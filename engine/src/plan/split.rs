//! Deciding the parts: the split node sizes them over the devices (or, for a split shared
//! between processes, over every process's devices, keeping this process's parts), given the
//! largest halo and the alignment the per-part nodes downstream need.

use petgraph::stable_graph::NodeIndex;

use super::{PlanError, SharedSplit, SplitCtx, plan_err};
use crate::device::DeviceInfo;
use crate::graph::Graph;
use crate::node::{Node, Part, SubjectOf, Vocabulary};

/// What the split decided for this process.
#[derive(Debug)]
pub(super) struct ChosenParts<V: Vocabulary> {
    /// This process's parts, on its own devices.
    pub parts: Vec<Part<V>>,
    pub stream_slots: Option<usize>,
    pub fallback: Option<String>,
}

/// Runs the split node `split` (the first of `per_part`) and checks what it returns.
pub(super) fn choose_parts<N: Node>(
    graph: &Graph<N>,
    split: NodeIndex,
    per_part: &[NodeIndex],
    devices: &[DeviceInfo],
    weights: &[f64],
    subject: &SubjectOf<N>,
    shared: Option<&SharedSplit>,
) -> Result<ChosenParts<N::V>, PlanError> {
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
            subject,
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
    let parts = match shared {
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
    Ok(ChosenParts {
        parts,
        stream_slots: s.stream_slots,
        fallback: s.fallback,
    })
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}

fn lcm(a: usize, b: usize) -> usize {
    a / gcd(a, b) * b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignments_combine_to_their_least_common_multiple() {
        assert_eq!([4, 6, 1].into_iter().fold(1, lcm), 12);
        assert_eq!([1].into_iter().fold(1, lcm), 1);
    }
}
