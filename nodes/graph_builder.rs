//! Graphs built in code: typed nodes and the edges between them, written as graph-file text in
//! this one place and read back by the graph parser. A program states its graph with the types
//! a file is checked against (a misspelt kind, field or value does not compile), edges refer to
//! nodes it added (not to names it could mistype), and the graph gets the validation a file
//! gets.

use drr_engine::graph::{GRAPH_VERSION, ron_options};
use drr_engine::{Graph, GraphError, Node, Problem};
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde::ser::{SerializeMap, Serializer};

/// A node added to a [`GraphBuilder`], to draw edges from and to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NodeRef(usize);

/// Nodes (named, in order) and edges, to be written as a graph file.
#[derive(Clone, Debug)]
pub struct GraphBuilder<N> {
    nodes: Vec<(String, N)>,
    edges: Vec<(NodeRef, NodeRef)>,
}

impl<N> Default for GraphBuilder<N> {
    fn default() -> Self {
        GraphBuilder {
            nodes: Vec::new(),
            edges: Vec::new(),
        }
    }
}

/// The graph file's shape, as the parser reads it (`version`, `nodes` in order, `edges`).
#[derive(Serialize)]
struct FileText<'a, N> {
    version: u32,
    nodes: Nodes<'a, N>,
    edges: Vec<(&'a str, &'a str)>,
}

/// The `nodes: { "name": Kind(...), ... }` map, in the order the nodes were added.
struct Nodes<'a, N>(&'a [(String, N)]);

impl<N: Serialize> Serialize for Nodes<'_, N> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (name, node) in self.0 {
            map.serialize_entry(name, node)?;
        }
        map.end()
    }
}

impl<N: Serialize> GraphBuilder<N> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `node` named `name` (the name labels it in plans, traces and messages).
    pub fn node(&mut self, name: impl Into<String>, node: N) -> NodeRef {
        self.nodes.push((name.into(), node));
        NodeRef(self.nodes.len() - 1)
    }

    /// An edge from `from`'s output to `to`'s input.
    pub fn edge(&mut self, from: NodeRef, to: NodeRef) {
        self.edges.push((from, to));
    }

    /// Adds `node` fed by `from`: the next step of a chain.
    pub fn after(&mut self, from: NodeRef, name: impl Into<String>, node: N) -> NodeRef {
        let to = self.node(name, node);
        self.edge(from, to);
        to
    }

    /// The graph file's text (RON, written as graph files are read).
    pub fn to_ron(&self) -> Result<String, ron::Error> {
        let name = |r: NodeRef| self.nodes[r.0].0.as_str();
        let file = FileText {
            version: GRAPH_VERSION,
            nodes: Nodes(&self.nodes),
            edges: self
                .edges
                .iter()
                .map(|&(a, b)| (name(a), name(b)))
                .collect(),
        };
        ron_options().to_string_pretty(&file, ron::ser::PrettyConfig::default())
    }
}

impl<N: Node + Serialize + DeserializeOwned> GraphBuilder<N> {
    /// The graph, parsed and validated as a file named `file` would be.
    pub fn build(&self, file: &str) -> Result<Graph<N>, GraphError> {
        let text = self.to_ron().map_err(|e| GraphError::Invalid {
            file: file.to_string(),
            problems: vec![Problem::at(None, format!("cannot write the graph: {e}"))],
        })?;
        Graph::parse(file, &text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brick::Model;
    use crate::vocab::{
        Composite, Decompose, DrrNode, On, Policy, PreFilter, PreOp, RayMarch, Sampler, Storage,
    };

    #[test]
    fn a_built_graph_parses_to_the_nodes_it_was_given() {
        let split = DrrNode::Decompose(Decompose {
            policy: Policy::LoadBalanced,
            bricks_per_device: 2,
            ..Decompose::default()
        });
        let mu = DrrNode::PreFilter(PreFilter {
            ops: vec![
                PreOp::HuToMu {
                    mu_water_per_mm: 0.0194,
                },
                PreOp::Downsample { factor: 2 },
            ],
        });
        let march = DrrNode::RayMarch(RayMarch {
            model: Model::Nearest,
            step_voxels: 0.7,
            sampler: Sampler::Buffer,
            storage: Storage::F16,
            ..RayMarch::default()
        });
        let sum = DrrNode::Composite(Composite { on: On::Host });
        let mut b = GraphBuilder::new();
        let s = b.node("split \"one\"", split.clone());
        let m = b.after(s, "mu", mu.clone());
        let r = b.after(m, "march", march.clone());
        b.after(r, "sum", sum.clone());
        let g = b.build("built").unwrap();
        let nodes: Vec<(String, DrrNode)> = g
            .order
            .iter()
            .map(|&i| (g.node(i).name.clone(), g.node(i).node.clone()))
            .collect();
        assert_eq!(
            nodes,
            vec![
                ("split \"one\"".to_string(), split),
                ("mu".into(), mu),
                ("march".into(), march),
                ("sum".into(), sum),
            ]
        );
        assert_eq!(g.node(g.output).name, "sum");
    }

    #[test]
    fn a_built_graph_gets_the_checks_a_file_gets() {
        // Two marches and no decomposition: the parser's own messages, not a silent graph.
        let march = DrrNode::RayMarch(RayMarch {
            model: Model::Trilinear,
            step_voxels: -1.0,
            sampler: Sampler::Auto,
            storage: Storage::F32,
            ..RayMarch::default()
        });
        let mut b = GraphBuilder::new();
        let a = b.node("a", march.clone());
        b.after(a, "b", march);
        let e = b.build("bad").unwrap_err().to_string();
        assert!(e.starts_with("bad:"), "{e}");
        assert!(e.contains("step_voxels"), "{e}");
    }
}
