//! RON graph file -> validated [`Graph`]. The file's `version:` is read first; parsing is
//! strict (unknown fields and variants are errors with ron's line:col and the valid
//! alternatives); then every semantic problem is collected and reported at once.

use std::collections::{HashMap, HashSet};
use std::fmt;
use std::marker::PhantomData;

use petgraph::algo::{tarjan_scc, toposort};
use petgraph::stable_graph::{NodeIndex, StableDiGraph};
use petgraph::visit::{EdgeRef, IntoEdgeReferences};
use serde::de::{DeserializeOwned, MapAccess, Visitor};
use serde::{Deserialize, Deserializer};

use crate::device::MAX_COMPUTE_QUEUES;
use crate::node::{Node, Port, Role, role_of};
use crate::source_map::{Position, SourceMap};

/// The graph file version this engine reads.
pub const GRAPH_VERSION: u32 = 1;

/// One problem in a graph file, with where it is and, when we can tell, what was meant.
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    pub pos: Option<Position>,
    pub message: String,
    pub help: Option<String>,
    /// A knock-on problem: it follows from this one (`the edge at 21:19`), and goes away when
    /// that is fixed. None for a root cause; root causes are listed first.
    pub follows_from: Option<String>,
}

impl Problem {
    pub fn at(pos: Option<Position>, message: impl Into<String>) -> Problem {
        Problem {
            pos,
            message: message.into(),
            help: None,
            follows_from: None,
        }
    }
    fn help(mut self, help: Option<String>) -> Problem {
        self.help = help;
        self
    }
    fn follows_from(mut self, cause: Option<String>) -> Problem {
        self.follows_from = cause;
        self
    }
}

/// Why [`Graph::splice_after`] could not insert a node.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SpliceError {
    #[error("the node has no output port {port}")]
    NoPort { port: usize },
    #[error("{kind} cannot be inserted on a {edge} edge")]
    Kind {
        kind: String,
        edge: crate::node::PortKind,
    },
    #[error("a node named `{0}` already exists")]
    NameTaken(String),
}

#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("{file}: {source}")]
    Io {
        file: String,
        source: std::io::Error,
    },
    #[error("{}", render_problems(.file, .problems))]
    Invalid {
        file: String,
        problems: Vec<Problem>,
    },
}

impl GraphError {
    pub fn problems(&self) -> &[Problem] {
        match self {
            GraphError::Invalid { problems, .. } => problems,
            GraphError::Io { .. } => &[],
        }
    }
}

fn render_problems(file: &str, problems: &[Problem]) -> String {
    let mut s = String::new();
    for (i, p) in problems.iter().enumerate() {
        if i > 0 {
            s.push('\n');
        }
        match p.pos {
            Some(pos) => s.push_str(&format!("{file}:{pos}: {}", p.message)),
            None => s.push_str(&format!("{file}: {}", p.message)),
        }
        if let Some(h) = &p.help {
            s.push_str(&format!("\n  help: {h}"));
        }
        if let Some(cause) = &p.follows_from {
            s.push_str(&format!("\n  note: follows from {cause}"));
        }
    }
    if problems.len() > 1 {
        s.push_str(&format!("\n{} problems in {file}", problems.len()));
        let knock_on = problems.iter().filter(|p| p.follows_from.is_some()).count();
        if knock_on > 0 {
            s.push_str(&format!(
                ", {knock_on} of them following from the {} before them",
                if problems.len() - knock_on == 1 {
                    "one"
                } else {
                    "ones"
                }
            ));
        }
    }
    s
}

/// The closest candidate to `word`, if it is close enough to be a likely typo.
pub fn did_you_mean<'a>(
    word: &str,
    candidates: impl IntoIterator<Item = &'a str>,
) -> Option<String> {
    closest(word, candidates).map(|c| format!("did you mean `{c}`?"))
}

fn closest<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    candidates
        .into_iter()
        .map(|c| {
            (
                strsim::jaro_winkler(&word.to_lowercase(), &c.to_lowercase()),
                c,
            )
        })
        .filter(|(score, _)| *score > 0.8)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, c)| c)
}

/// The `nodes: { "name": Kind(...), ... }` map, kept in file order with duplicates visible.
struct NodeList<N>(Vec<(String, N)>);

impl<'de, N: Deserialize<'de>> Deserialize<'de> for NodeList<N> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<N>(PhantomData<N>);
        impl<'de, N: Deserialize<'de>> Visitor<'de> for V<N> {
            type Value = NodeList<N>;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a map from node names to nodes, e.g. { \"march\": RayMarch(...) }")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
                let mut v = Vec::new();
                while let Some(entry) = map.next_entry::<String, N>()? {
                    v.push(entry);
                }
                Ok(NodeList(v))
            }
        }
        d.deserialize_map(V(PhantomData))
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[serde(bound = "N: Deserialize<'de>")]
struct GraphFile<N> {
    // Checked before the strict parse; kept here so the schema documents it.
    #[allow(dead_code)]
    version: u32,
    #[serde(default)]
    description: Option<String>,
    nodes: NodeList<N>,
    edges: Vec<(String, String)>,
    #[serde(default)]
    placement: PlacementSpec,
}

/// Where a graph's parts may go.
#[derive(Clone, Debug, Default, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlacementSpec {
    /// Devices that may hold parts, by index, type or name; empty: every device.
    #[serde(default)]
    pub devices: Vec<crate::node::DeviceSelector>,
    /// In-order compute queues per device (1 to [`MAX_COMPUTE_QUEUES`]); a device's parts take
    /// them in turn, so the kernels of two parts may run side by side. Default: what the
    /// backend gives the device (one on OpenCL: two ran 8% slower on an H100, whose march is
    /// bound by memory, and PoCL runs every queue's kernels on one thread pool).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compute_queues: Option<u8>,
}

/// Read before anything else, so a file from a newer drr says so instead of failing on fields
/// this version does not know.
#[derive(Deserialize)]
struct VersionProbe {
    version: Option<serde::de::IgnoredAny>,
}

#[derive(Deserialize)]
struct VersionOnly {
    version: Option<i64>,
}

#[derive(Clone, Debug)]
pub struct GraphNode<N> {
    pub name: String,
    pub node: N,
    pub pos: Option<Position>,
}

/// An edge from output port `from_port` to input port `to_port`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Link {
    pub from_port: usize,
    pub to_port: usize,
}

/// A validated graph: names resolved, ports typed and connected, acyclic, one output.
#[derive(Clone, Debug)]
pub struct Graph<N> {
    pub file: String,
    pub description: Option<String>,
    pub placement: PlacementSpec,
    pub graph: StableDiGraph<GraphNode<N>, Link>,
    /// Nodes in a topological order (file order breaks ties).
    pub order: Vec<NodeIndex>,
    /// The node whose unconnected image output is the frame.
    pub output: NodeIndex,
}

impl<N: Node + DeserializeOwned> Graph<N> {
    pub fn load(path: &std::path::Path) -> Result<Graph<N>, GraphError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| GraphError::Io {
            file: file.clone(),
            source,
        })?;
        Graph::parse(&file, &text)
    }

    /// Parses and validates `text`, naming it `file` in messages.
    pub fn parse(file: &str, text: &str) -> Result<Graph<N>, GraphError> {
        let invalid = |problems: Vec<Problem>| GraphError::Invalid {
            file: file.to_string(),
            problems,
        };
        let map = SourceMap::new(text);
        let opts = ron_options();

        // 1. The version, before anything else.
        match opts.from_str::<VersionProbe>(text) {
            Err(e) => return Err(invalid(vec![ron_problem(&e)])),
            Ok(VersionProbe { version: None }) => {
                return Err(invalid(vec![Problem::at(
                    Some(Position { line: 1, col: 1 }),
                    format!(
                        "missing `version:` field; this drr reads graph files of version {GRAPH_VERSION}"
                    ),
                )]));
            }
            Ok(_) => {}
        }
        let version = opts
            .from_str::<VersionOnly>(text)
            .ok()
            .and_then(|v| v.version);
        if version != Some(GRAPH_VERSION as i64) {
            let found = version.map_or_else(|| "not an integer".to_string(), |v| v.to_string());
            return Err(invalid(vec![Problem::at(
                map.field("version"),
                format!("unknown graph version {found}; this drr reads version {GRAPH_VERSION}"),
            )]));
        }

        // 2. Strict schema.
        let parsed: GraphFile<N> = opts
            .from_str(text)
            .map_err(|e| invalid(vec![ron_problem(&e)]))?;

        // 3. Semantics, every problem at once.
        let mut problems = Vec::new();
        let mut graph = StableDiGraph::new();
        let mut by_name: HashMap<String, NodeIndex> = HashMap::new();
        for (name, node) in parsed.nodes.0 {
            let pos = map.node(&name);
            for p in node.check() {
                problems.push(Problem::at(
                    map.node_field(&name, p.field),
                    format!("{name}.{}: {}", p.field, p.message),
                ));
            }
            if by_name.contains_key(&name) {
                problems.push(Problem::at(pos, format!("node `{name}` is declared twice")));
                continue;
            }
            if name.is_empty() || name.contains('.') {
                problems.push(Problem::at(
                    pos,
                    format!("node name `{name}` must be non-empty and contain no `.`"),
                ));
            }
            let idx = graph.add_node(GraphNode {
                name: name.clone(),
                node,
                pos,
            });
            by_name.insert(name, idx);
        }
        if graph.node_count() == 0 {
            problems.push(Problem::at(map.field("nodes"), "the graph has no nodes"));
        }
        if let Some(n) = parsed.placement.compute_queues {
            if !(1..=MAX_COMPUTE_QUEUES).contains(&n) {
                problems.push(Problem::at(
                    map.section_field("placement", "compute_queues"),
                    format!(
                        "placement.compute_queues: {n} is not a number of compute queues from 1 to {MAX_COMPUTE_QUEUES}"
                    ),
                ));
            }
        }

        let names: Vec<String> = by_name.keys().cloned().collect();
        let mut fed_by: HashMap<(NodeIndex, usize), String> = HashMap::new();
        // Nodes an edge meant to connect but could not (by name, or by the name an unknown one
        // was likely meant to be), and the edge: their open ports are knock-on problems.
        let mut knocked: HashMap<NodeIndex, String> = HashMap::new();
        let mut first_broken: Option<String> = None;
        for (i, (from, to)) in parsed.edges.iter().enumerate() {
            let (from_pos, to_pos) = map
                .edge(i)
                .map_or((None, None), |(a, b)| (Some(a), Some(b)));
            let knock = |knocked: &mut HashMap<NodeIndex, String>, first: &mut Option<String>| {
                let cause = from_pos.map_or_else(
                    || format!("edge {i} ({from} -> {to})"),
                    |p| format!("the edge at {p} ({from} -> {to})"),
                );
                first.get_or_insert_with(|| cause.clone());
                for end in [from, to] {
                    let name = end.split_once('.').map_or(end.as_str(), |(n, _)| n);
                    let meant = by_name.get(name).or_else(|| {
                        closest(name, names.iter().map(String::as_str)).and_then(|c| by_name.get(c))
                    });
                    if let Some(&idx) = meant {
                        knocked.entry(idx).or_insert_with(|| cause.clone());
                    }
                }
            };
            let src = resolve_end(&graph, &by_name, &names, from, from_pos, true);
            let dst = resolve_end(&graph, &by_name, &names, to, to_pos, false);
            let (Ok((a, ap)), Ok((b, bp))) = (&src, &dst) else {
                problems.extend(src.err());
                problems.extend(dst.err());
                knock(&mut knocked, &mut first_broken);
                continue;
            };
            let (a, ap, b, bp) = (*a, *ap, *b, *bp);
            let out_port = graph[a].node.outputs()[ap];
            let in_port = graph[b].node.inputs()[bp];
            let (an, bn) = (&graph[a].name, &graph[b].name);
            if out_port.kind != in_port.kind {
                problems.push(Problem::at(
                    from_pos,
                    format!(
                        "edge {an}.{} -> {bn}.{}: {an}.{} is a {} but {bn}.{} takes a {}",
                        out_port.name,
                        in_port.name,
                        out_port.name,
                        out_port.kind,
                        in_port.name,
                        in_port.kind
                    ),
                ));
                knock(&mut knocked, &mut first_broken);
                continue;
            }
            let label = format!("{an}.{}", out_port.name);
            if let Some(prev) = fed_by.get(&(b, bp)) {
                problems.push(Problem::at(
                    to_pos,
                    format!(
                        "input {bn}.{} is fed twice: by {prev} and by {label}",
                        in_port.name
                    ),
                ));
                knock(&mut knocked, &mut first_broken);
                continue;
            }
            fed_by.insert((b, bp), label);
            graph.add_edge(
                a,
                b,
                Link {
                    from_port: ap,
                    to_port: bp,
                },
            );
        }

        // Unconnected inputs.
        let mut splits = Vec::new();
        for idx in graph.node_indices() {
            let n = &graph[idx];
            let (ins, outs) = (n.node.inputs(), n.node.outputs());
            if role_of(ins, outs) == Role::Split {
                splits.push(idx);
            }
            for (k, p) in ins.iter().enumerate() {
                if !fed_by.contains_key(&(idx, k)) {
                    let hint = p.kind.per_part().then(|| {
                        format!(
                            "{}.{} takes one {} per part: connect it downstream of the node that splits the volume",
                            n.name, p.name, p.kind
                        )
                    });
                    problems.push(
                        Problem::at(
                            n.pos,
                            format!("input {}.{} ({}) is not connected", n.name, p.name, p.kind),
                        )
                        .help(hint)
                        .follows_from(knocked.get(&idx).cloned()),
                    );
                }
            }
        }
        if splits.len() > 1 {
            let list: Vec<_> = splits.iter().map(|&i| graph[i].name.as_str()).collect();
            problems.push(Problem::at(
                graph[splits[1]].pos,
                format!(
                    "only one node may split the volume, found: {}",
                    list.join(", ")
                ),
            ));
        }

        // Cycles.
        let mut cyclic = false;
        for scc in tarjan_scc(&graph) {
            let self_loop = scc.len() == 1 && graph.find_edge(scc[0], scc[0]).is_some();
            if scc.len() > 1 || self_loop {
                cyclic = true;
                let path = cycle_path(&graph, &scc);
                let first = path.iter().filter_map(|&i| graph[i].pos).min();
                let names: Vec<&str> = path.iter().map(|&i| graph[i].name.as_str()).collect();
                problems.push(Problem::at(
                    first,
                    format!("cycle: {} -> {}", names.join(" -> "), names[0]),
                ));
            }
        }

        // Exactly one unconnected output, and it must be the image.
        let mut open_outputs = Vec::new();
        for idx in graph.node_indices() {
            let used: HashSet<usize> = graph.edges(idx).map(|e| e.weight().from_port).collect();
            for (k, p) in graph[idx].node.outputs().iter().enumerate() {
                if !used.contains(&k) {
                    open_outputs.push((idx, *p));
                }
            }
        }
        let output = match open_outputs.as_slice() {
            [(idx, p)] if p.kind == crate::node::PortKind::Image => Some(*idx),
            [] if graph.node_count() > 0 && !cyclic => {
                problems.push(Problem::at(
                    map.field("edges"),
                    "the graph has no output: leave the final image output unconnected",
                ));
                None
            }
            _ => {
                // The outputs left open once the broken edges are made: if they are the one
                // image, every open output is a knock-on of those edges.
                let left: Vec<_> = open_outputs
                    .iter()
                    .filter(|(idx, _)| !knocked.contains_key(idx))
                    .collect();
                let fine_without =
                    matches!(left.as_slice(), [(_, p)] if p.kind == crate::node::PortKind::Image);
                for (idx, p) in &open_outputs {
                    let n = &graph[*idx];
                    if p.kind != crate::node::PortKind::Image || open_outputs.len() > 1 {
                        let cause = match knocked.get(idx) {
                            Some(c) => Some(c.clone()),
                            None if fine_without => first_broken.clone(),
                            None => None,
                        };
                        problems.push(
                            Problem::at(
                                n.pos,
                                format!(
                                    "output {}.{} ({}) is not connected; a graph ends in exactly one unconnected Image output",
                                    n.name, p.name, p.kind
                                ),
                            )
                            .follows_from(cause),
                        );
                    }
                }
                None
            }
        };

        // Root causes first, then what follows from them; each in file order.
        problems.sort_by_key(|p| (p.follows_from.is_some(), p.pos));
        if !problems.is_empty() {
            return Err(invalid(problems));
        }
        let order =
            toposort(&graph, None).map_err(|_| invalid(vec![Problem::at(None, "cycle")]))?;
        // Stable, file-ordered topological order: Kahn's algorithm with the smallest index first.
        let order = stable_topo(&graph, order.len());
        Ok(Graph {
            file: file.to_string(),
            description: parsed.description,
            placement: parsed.placement,
            graph,
            order,
            output: output.expect("checked above"),
        })
    }
}

impl<N: Node> Graph<N> {
    pub fn node(&self, idx: NodeIndex) -> &GraphNode<N> {
        &self.graph[idx]
    }

    /// Upstream (node, output port) feeding input `port` of `idx`.
    pub fn source_of(&self, idx: NodeIndex, port: usize) -> Option<(NodeIndex, usize)> {
        self.graph
            .edges_directed(idx, petgraph::Direction::Incoming)
            .find(|e| e.weight().to_port == port)
            .map(|e| (e.source(), e.weight().from_port))
    }

    pub fn role(&self, idx: NodeIndex) -> Role {
        let n = &self.graph[idx].node;
        role_of(n.inputs(), n.outputs())
    }

    pub fn find(&self, name: &str) -> Option<NodeIndex> {
        self.graph
            .node_indices()
            .find(|&i| self.graph[i].name == name)
    }

    pub fn node_mut(&mut self, idx: NodeIndex) -> &mut N {
        &mut self.graph[idx].node
    }

    /// Nodes in topological order.
    pub fn nodes(&self) -> impl Iterator<Item = (NodeIndex, &GraphNode<N>)> {
        self.order.iter().map(|&i| (i, &self.graph[i]))
    }

    /// Inserts `node` on output port `port` of `after`: it takes that output as its single
    /// input and feeds everything the output fed (or becomes the graph's output). The new node
    /// must have one input and one output of the port's kind.
    pub fn splice_after(
        &mut self,
        after: NodeIndex,
        port: usize,
        name: &str,
        node: N,
    ) -> Result<NodeIndex, SpliceError> {
        let kind = self.graph[after]
            .node
            .outputs()
            .get(port)
            .ok_or(SpliceError::NoPort { port })?
            .kind;
        let (ins, outs) = (node.inputs(), node.outputs());
        if ins.len() != 1 || outs.len() != 1 || ins[0].kind != kind || outs[0].kind != kind {
            return Err(SpliceError::Kind {
                kind: node.kind().to_string(),
                edge: kind,
            });
        }
        if self.find(name).is_some() {
            return Err(SpliceError::NameTaken(name.to_string()));
        }
        let fed: Vec<_> = self
            .graph
            .edges(after)
            .filter(|e| e.weight().from_port == port)
            .map(|e| (e.id(), e.target(), e.weight().to_port))
            .collect();
        let was_open = fed.is_empty();
        for (id, _, _) in &fed {
            self.graph.remove_edge(*id);
        }
        let new = self.graph.add_node(GraphNode {
            name: name.to_string(),
            node,
            pos: None,
        });
        self.graph.add_edge(
            after,
            new,
            Link {
                from_port: port,
                to_port: 0,
            },
        );
        for (_, target, to_port) in fed {
            self.graph.add_edge(
                new,
                target,
                Link {
                    from_port: 0,
                    to_port,
                },
            );
        }
        if after == self.output && was_open {
            self.output = new;
        }
        self.order = stable_topo(&self.graph, self.graph.node_count());
        Ok(new)
    }
}

impl<N: Node> fmt::Display for Graph<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "graph {} (version {GRAPH_VERSION})", self.file)?;
        if let Some(d) = &self.description {
            writeln!(f, "  {d}")?;
        }
        for &idx in &self.order {
            let n = &self.graph[idx];
            let ins: Vec<String> = (0..n.node.inputs().len())
                .map(|k| {
                    let p = n.node.inputs()[k];
                    match self.source_of(idx, k) {
                        Some((s, sp)) => {
                            format!(
                                "{} <- {}.{}",
                                p.name,
                                self.graph[s].name,
                                self.graph[s].node.outputs()[sp].name
                            )
                        }
                        None => format!("{} <- ?", p.name),
                    }
                })
                .collect();
            let noop = if n.node.is_noop() {
                "  (no-op: pruned)"
            } else {
                ""
            };
            writeln!(
                f,
                "  {:<10} {:<13} {:?}  {}{}",
                n.name,
                n.node.kind(),
                self.role(idx),
                ins.join(", "),
                noop
            )?;
        }
        write!(f, "  output: {}", self.graph[self.output].name)
    }
}

fn stable_topo<N>(graph: &StableDiGraph<GraphNode<N>, Link>, n: usize) -> Vec<NodeIndex> {
    let mut indeg: HashMap<NodeIndex, usize> = graph.node_indices().map(|i| (i, 0)).collect();
    for e in graph.edge_references() {
        *indeg.get_mut(&e.target()).expect("node") += 1;
    }
    let mut ready: std::collections::BTreeSet<NodeIndex> = indeg
        .iter()
        .filter(|(_, d)| **d == 0)
        .map(|(i, _)| *i)
        .collect();
    let mut order = Vec::with_capacity(n);
    while let Some(i) = ready.pop_first() {
        order.push(i);
        for e in graph.edges(i) {
            let d = indeg.get_mut(&e.target()).expect("node");
            *d -= 1;
            if *d == 0 {
                ready.insert(e.target());
            }
        }
    }
    order
}

/// A cycle through the strongly connected component `scc`, starting at its first node in file
/// order.
fn cycle_path<N>(graph: &StableDiGraph<GraphNode<N>, Link>, scc: &[NodeIndex]) -> Vec<NodeIndex> {
    let members: HashSet<NodeIndex> = scc.iter().copied().collect();
    let start = *scc.iter().min().expect("non-empty");
    // Breadth-first from start back to start inside the component.
    let mut prev: HashMap<NodeIndex, NodeIndex> = HashMap::new();
    let mut queue = std::collections::VecDeque::from([start]);
    while let Some(u) = queue.pop_front() {
        for v in graph.neighbors(u) {
            if !members.contains(&v) {
                continue;
            }
            if v == start {
                let mut path = vec![u];
                let mut cur = u;
                while cur != start {
                    cur = prev[&cur];
                    path.push(cur);
                }
                path.reverse();
                return path;
            }
            if let std::collections::hash_map::Entry::Vacant(e) = prev.entry(v) {
                e.insert(u);
                queue.push_back(v);
            }
        }
    }
    vec![start]
}

/// Resolves `node` or `node.port` to (node, port index) on the output side (`outgoing`) or
/// the input side.
fn resolve_end<N: Node>(
    graph: &StableDiGraph<GraphNode<N>, Link>,
    by_name: &HashMap<String, NodeIndex>,
    names: &[String],
    end: &str,
    pos: Option<Position>,
    outgoing: bool,
) -> Result<(NodeIndex, usize), Problem> {
    let side = if outgoing { "output" } else { "input" };
    let (node_name, port_name) = match end.split_once('.') {
        Some((n, p)) => (n, Some(p)),
        None => (end, None),
    };
    let Some(&idx) = by_name.get(node_name) else {
        return Err(
            Problem::at(pos, format!("edge names unknown node `{node_name}`"))
                .help(did_you_mean(node_name, names.iter().map(String::as_str))),
        );
    };
    let node = &graph[idx].node;
    let ports: &[Port] = if outgoing {
        node.outputs()
    } else {
        node.inputs()
    };
    let list = || {
        ports
            .iter()
            .map(|p| format!("{node_name}.{}", p.name))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match port_name {
        Some(p) => match ports.iter().position(|q| q.name == p) {
            Some(k) => Ok((idx, k)),
            None if ports.is_empty() => Err(Problem::at(
                pos,
                format!("{node_name} ({}) has no {side}s", node.kind()),
            )),
            None => Err(Problem::at(
                pos,
                format!(
                    "{node_name} ({}) has no {side} `{p}`; its {side}s: {}",
                    node.kind(),
                    list()
                ),
            )
            .help(did_you_mean(p, ports.iter().map(|q| q.name)))),
        },
        None => match ports.len() {
            1 => Ok((idx, 0)),
            0 => Err(Problem::at(
                pos,
                format!("{node_name} ({}) has no {side}s", node.kind()),
            )),
            _ => Err(Problem::at(
                pos,
                format!("{node_name} has several {side}s ({}); name one", list()),
            )),
        },
    }
}

/// A ron error as a problem, with a suggestion for misspelled variants and fields.
fn ron_problem(e: &ron::error::SpannedError) -> Problem {
    let pos = Some(Position {
        line: e.span.start.line,
        col: e.span.start.col,
    });
    let help = match &e.code {
        ron::Error::NoSuchEnumVariant {
            expected, found, ..
        } => did_you_mean(found, expected.iter().copied()),
        ron::Error::NoSuchStructField {
            expected, found, ..
        } => did_you_mean(found, expected.iter().copied()),
        _ => None,
    };
    Problem::at(pos, e.code.to_string()).help(help)
}

/// RON as graph files use it: optional fields without `Some(...)`, and `Kind(field: ..)` for
/// a variant that wraps a struct.
pub fn ron_options() -> ron::Options {
    ron::Options::default()
        .with_default_extension(ron::extensions::Extensions::IMPLICIT_SOME)
        .with_default_extension(ron::extensions::Extensions::UNWRAP_VARIANT_NEWTYPES)
}

/// Deserialises a value from RON the way graph files are read.
pub fn from_ron<T: DeserializeOwned>(text: &str) -> Result<T, Problem> {
    ron_options().from_str(text).map_err(|e| ron_problem(&e))
}
