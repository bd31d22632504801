//! The nodes in the three groups the plan instantiates in turn: the whole nodes before the
//! first per-part node, the per-part nodes (the split first; instantiated part by part), and
//! the rest (gathers and whole nodes after them).

use petgraph::stable_graph::NodeIndex;

use crate::graph::Graph;
use crate::node::{Node, Role};

#[derive(Clone, Debug, PartialEq, Eq)]
pub(super) struct NodeGroups {
    pub prefix: Vec<NodeIndex>,
    pub per_part: Vec<NodeIndex>,
    pub suffix: Vec<NodeIndex>,
}

impl NodeGroups {
    /// The groups, each in the graph's topological order.
    pub fn of<N: Node>(graph: &Graph<N>) -> NodeGroups {
        let is_per_part = |idx: NodeIndex| matches!(graph.role(idx), Role::Split | Role::PerPart);
        let first_part = graph
            .order
            .iter()
            .position(|&i| is_per_part(i))
            .unwrap_or(graph.order.len());
        let (prefix, rest) = graph.order.split_at(first_part);
        let (per_part, suffix) = rest.iter().partition(|&&i| is_per_part(i));
        NodeGroups {
            prefix: prefix.to_vec(),
            per_part,
            suffix,
        }
    }

    /// The nodes pruned as no-ops, per-part ones first, then the rest, then the prefix (the
    /// order the plan prints them in).
    pub fn pruned<N: Node>(&self, graph: &Graph<N>) -> Vec<String> {
        let mut pruned: Vec<String> = Vec::new();
        for &idx in self.per_part.iter().chain(&self.suffix).chain(&self.prefix) {
            let gn = graph.node(idx);
            if gn.node.is_noop() && !pruned.contains(&gn.name) {
                pruned.push(gn.name.clone());
            }
        }
        pruned
    }
}
