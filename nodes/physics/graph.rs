//! The graph a physics request renders with, built from a plain graph (a chain Decompose ->
//! PreFilter* -> RayMarch -> PostFilter* -> Composite -> GlobalFilter*):
//!
//! - a spectrum: the HU (`HuToMu` dropped) into the graph's march with `materials`, which
//!   integrates all M materials' densities in one pass into M planes, its composite's M-plane
//!   image into a `packed` `Polychromatic` node. A graph with post-filters (which act on
//!   one-plane tiles) marches once per material instead: one branch per material after the
//!   split (`Material` replaces `HuToMu`, then the march, post-filters and composite), the M
//!   images into `Polychromatic`'s inputs;
//! - scatter or noise: a `GlobalFilter` "detector" on the intensity (after `BeerLambert` when
//!   monochromatic), then `LineIntegral` back to -ln(I/I0) unless the output is exponential;
//! - the graph's own global filters after all that.
//!
//! With no physics requested nothing here runs: the caller keeps the graph as it is.

use drr_engine::Graph;
use drr_engine::graph::ron_options;

use crate::render::{DrrError, DrrGraph};
use crate::vocab::{
    DensityCurve, DetectorResponse, DrrNode, GlobalFilter, GlobalOp, MarchMaterials, On,
    PolyOutput, Polychromatic, PreFilter, PreOp, ScatterFrom,
};

use super::materials::{DEEPDRR_MATERIALS, DEEPDRR_THRESHOLDS_HU};

/// Polychromatic transmission: spectrum, bins, materials and how HU map to them.
#[derive(Clone, Debug, PartialEq)]
pub struct SpectralOptions {
    /// A built-in spectrum name or a CSV file.
    pub spectrum: String,
    pub bins: u32,
    /// Built-in μ/ρ table names, one per material (at most 4).
    pub materials: Vec<String>,
    /// HU upper bounds of every material but the last, ascending (with `Thresholds`).
    pub upper_hu: Vec<f32>,
    pub density: DensityCurve,
    pub detector: DetectorResponse,
    pub source: MaterialSource,
}

/// Where each voxel's material comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MaterialSource {
    /// The voxel's HU against `upper_hu`; the density from HU by `density`.
    #[default]
    Thresholds,
    /// A label volume: the volume rendered is the CT coded by its labels
    /// (`labels::code_labels`, which applies the densities), read by `LabelMaterial` ops.
    /// The per-material marches only.
    Labels,
}

impl SpectralOptions {
    /// DeepDRR's materials and thresholds, Schneider densities, an energy-integrating detector.
    pub fn deepdrr(spectrum: &str, bins: u32) -> SpectralOptions {
        SpectralOptions {
            spectrum: spectrum.to_string(),
            bins,
            materials: DEEPDRR_MATERIALS.iter().map(|m| m.to_string()).collect(),
            upper_hu: DEEPDRR_THRESHOLDS_HU.to_vec(),
            density: DensityCurve::Schneider,
            detector: DetectorResponse::EnergyIntegrating,
            source: MaterialSource::Thresholds,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScatterOptions {
    pub spr: f32,
    pub width: super::scatter::ScatterWidth,
    pub source: ScatterFrom,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseOptions {
    pub photons_per_pixel: f64,
    pub electronic_sigma: f64,
    pub seed: u64,
}

/// What physics a render asks for; all `None`: none (the graph is left alone).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PhysicsOptions {
    pub spectral: Option<SpectralOptions>,
    pub scatter: Option<ScatterOptions>,
    pub noise: Option<NoiseOptions>,
}

impl PhysicsOptions {
    pub fn is_empty(&self) -> bool {
        self.spectral.is_none() && self.scatter.is_none() && self.noise.is_none()
    }
}

/// The plain graph's chain, by role.
struct Chain {
    split: (String, DrrNode),
    /// Pre-filter ops before the HU conversion (on HU) and after it (on attenuation).
    pre_hu: Vec<PreOp>,
    pre_mu: Vec<PreOp>,
    hu_to_mu: bool,
    march: (String, DrrNode),
    posts: Vec<(String, DrrNode)>,
    sum: (String, DrrNode),
    tail: Vec<(String, GlobalFilter)>,
}

fn invalid(m: impl Into<String>) -> DrrError {
    DrrError::Physics(super::PhysicsError::Graph(m.into()))
}

fn chain_of(g: &DrrGraph) -> Result<Chain, DrrError> {
    let not_chain = |what: &str| {
        invalid(format!(
            "{}: physics needs a chain Decompose -> PreFilter -> RayMarch -> PostFilter -> \
             Composite -> GlobalFilter; {what}",
            g.file
        ))
    };
    let (mut split, mut march, mut sum) = (None, None, None);
    let (mut pre_hu, mut pre_mu, mut hu_to_mu) = (Vec::new(), Vec::new(), false);
    let (mut posts, mut tail) = (Vec::new(), Vec::new());
    // Every kind but Polychromatic has one input: in topological order, a chain.
    for (_, n) in g.nodes() {
        let named = || (n.name.clone(), n.node.clone());
        match &n.node {
            DrrNode::Decompose(_) if split.is_none() => split = Some(named()),
            DrrNode::PreFilter(p) if march.is_none() => {
                for op in &p.ops {
                    match op {
                        PreOp::HuToMu { .. } => hu_to_mu = true,
                        PreOp::Material { .. } | PreOp::LabelMaterial { .. } => {
                            return Err(not_chain("it already has Material ops"));
                        }
                        op if hu_to_mu => pre_mu.push(op.clone()),
                        op => pre_hu.push(op.clone()),
                    }
                }
            }
            DrrNode::RayMarch(_) if march.is_none() => march = Some(named()),
            DrrNode::PostFilter(_) if sum.is_none() => posts.push(named()),
            DrrNode::Composite(_) if sum.is_none() => sum = Some(named()),
            DrrNode::GlobalFilter(f) if sum.is_some() => tail.push((n.name.clone(), f.clone())),
            other => {
                return Err(not_chain(&format!(
                    "{} ({}) is out of place",
                    n.name,
                    drr_engine::Node::kind(other)
                )));
            }
        }
    }
    Ok(Chain {
        split: split.ok_or_else(|| not_chain("it has no Decompose"))?,
        pre_hu,
        pre_mu,
        hu_to_mu,
        march: march.ok_or_else(|| not_chain("it has no RayMarch"))?,
        posts,
        sum: sum.ok_or_else(|| not_chain("it has no Composite"))?,
        tail,
    })
}

/// Nodes and edges (`"name"` or `"name.port"` ends) written as a graph file.
#[derive(Default)]
struct Text {
    nodes: Vec<(String, DrrNode)>,
    edges: Vec<(String, String)>,
}

impl Text {
    fn node(&mut self, name: &str, node: DrrNode, from: Option<&str>) -> String {
        self.nodes.push((name.to_string(), node));
        if let Some(f) = from {
            self.edges.push((f.to_string(), name.to_string()));
        }
        name.to_string()
    }

    fn parse(&self, g: &DrrGraph) -> Result<DrrGraph, DrrError> {
        let mut text = String::from("(version: 1, nodes: {\n");
        for (name, node) in &self.nodes {
            text.push_str(&format!("  {name:?}: {},\n", ron(node)?));
        }
        text.push_str("}, edges: [\n");
        for (a, b) in &self.edges {
            text.push_str(&format!("  ({a:?}, {b:?}),\n"));
        }
        text.push_str(&format!("], placement: {})", ron(&g.placement)?));
        // Named apart from the file: its line:col are the rewritten graph's.
        let name = format!("{} with physics", g.file);
        Ok(Graph::parse(&name, &text)?)
    }
}

/// A value written as RON the way graph files are read.
fn ron<T: serde::Serialize>(v: &T) -> Result<String, DrrError> {
    ron_options()
        .to_string(v)
        .map_err(|e| invalid(format!("cannot write the physics graph: {e}")))
}

/// `graph` with the requested physics (see the module doc). A graph already ending in
/// `BeerLambert` keeps intensities: no `LineIntegral` is added and that `BeerLambert` goes.
pub fn apply_physics(graph: &DrrGraph, opts: &PhysicsOptions) -> Result<DrrGraph, DrrError> {
    build(graph, opts, true)
}

/// As [`apply_physics`], a spectrum always marched once per material (what a graph with
/// post-filters gets): `drr bench --only physics` times it beside the one-pass march.
pub fn apply_physics_per_material(
    graph: &DrrGraph,
    opts: &PhysicsOptions,
) -> Result<DrrGraph, DrrError> {
    build(graph, opts, false)
}

fn build(
    graph: &DrrGraph,
    opts: &PhysicsOptions,
    one_pass_allowed: bool,
) -> Result<DrrGraph, DrrError> {
    let mut c = chain_of(graph)?;
    // The tail's leading BeerLambert (--exponential) means "output intensities".
    let mut exponential = false;
    if let Some((_, first)) = c.tail.first_mut() {
        if first.ops.first() == Some(&GlobalOp::BeerLambert) {
            first.ops.remove(0);
            exponential = true;
        }
    }
    let detector = opts.scatter.is_some() || opts.noise.is_some();
    let mut t = Text::default();
    let split = t.node(&c.split.0, c.split.1.clone(), None);
    let mut last;
    if let Some(s) = &opts.spectral {
        if !c.hu_to_mu {
            return Err(invalid(
                "--spectrum needs HU voxels (the graph converts none: --hu-conversion none?)",
            ));
        }
        if let Some(op) = c
            .pre_mu
            .iter()
            .find(|op| !matches!(op, PreOp::Gaussian { .. } | PreOp::Downsample { .. }))
        {
            return Err(invalid(format!(
                "--spectrum: the graph's pre-filter op {op:?} after HuToMu acts on attenuation, \
                 which a polychromatic render does not have"
            )));
        }
        let labels = s.source == MaterialSource::Labels;
        if let (true, Some(op)) = (labels, c.pre_hu.first()) {
            return Err(invalid(format!(
                "--label-volume: the graph's pre-filter op {op:?} acts on HU before the \
                 materials, and label materials are coded from the volume's own HU"
            )));
        }
        let mut poly = Polychromatic {
            spectrum: s.spectrum.clone(),
            materials: s.materials.clone(),
            bins: s.bins,
            detector: s.detector,
            output: if detector || exponential {
                PolyOutput::Intensity
            } else {
                PolyOutput::LineIntegral
            },
            on: On::Auto,
            packed: false,
        };
        // Empty post-filters are pruned anyway.
        let busy = |n: &DrrNode| !matches!(n, DrrNode::PostFilter(p) if p.ops.is_empty());
        // Label volumes march per material: the coded volume is not HU.
        let one_pass = one_pass_allowed && !labels && !c.posts.iter().any(|(_, n)| busy(n));
        let mut ends = Vec::new();
        if one_pass {
            // One march for every material (`drr bench --only physics`, PoCL on 2 cores, 512³ at
            // 512²: 1.8x the plain DRR, against 5.3x for one march per material): it classifies
            // the HU, after the graph's smoothing or downsampling, which then act on HU.
            let mut at = split.clone();
            let ops: Vec<PreOp> = c.pre_hu.iter().chain(&c.pre_mu).cloned().collect();
            if !ops.is_empty() {
                at = t.node("hu", DrrNode::PreFilter(PreFilter { ops }), Some(&at));
            }
            let DrrNode::RayMarch(mut march) = c.march.1.clone() else {
                return Err(invalid("the chain's march is not a RayMarch"));
            };
            march.materials = Some(MarchMaterials {
                upper_hu: s.upper_hu.clone(),
                density: s.density,
            });
            at = t.node(&c.march.0, DrrNode::RayMarch(march), Some(&at));
            ends.push(t.node(&c.sum.0, c.sum.1.clone(), Some(&at)));
            poly.packed = true;
        }
        for m in (0..s.materials.len()).filter(|_| !one_pass) {
            let mut ops = c.pre_hu.clone();
            ops.push(if labels {
                PreOp::LabelMaterial { index: m as u32 }
            } else {
                PreOp::Material {
                    index: m as u32,
                    upper_hu: s.upper_hu.clone(),
                    density: s.density,
                }
            });
            ops.extend(c.pre_mu.iter().cloned());
            let pre = DrrNode::PreFilter(PreFilter { ops });
            let mut at = t.node(&format!("material{m}"), pre, Some(&split));
            at = t.node(&format!("{}{m}", c.march.0), c.march.1.clone(), Some(&at));
            for (name, post) in &c.posts {
                at = t.node(&format!("{name}{m}"), post.clone(), Some(&at));
            }
            at = t.node(&format!("{}{m}", c.sum.0), c.sum.1.clone(), Some(&at));
            ends.push(at);
        }
        last = t.node("spectrum", DrrNode::Polychromatic(poly), None);
        for (m, e) in ends.iter().enumerate() {
            let port = if one_pass {
                "channels".to_string()
            } else {
                format!("m{m}")
            };
            t.edges.push((e.clone(), format!("spectrum.{port}")));
        }
    } else {
        let pre = DrrNode::PreFilter(PreFilter {
            ops: [
                c.pre_hu.clone(),
                c.hu_to_mu
                    .then_some(PreOp::HuToMu {
                        mu_water_per_mm: hu_mu(graph),
                    })
                    .into_iter()
                    .collect(),
                c.pre_mu.clone(),
            ]
            .concat(),
        });
        last = t.node("mu", pre, Some(&split));
        last = t.node(&c.march.0, c.march.1.clone(), Some(&last));
        for (name, post) in &c.posts {
            last = t.node(name, post.clone(), Some(&last));
        }
        last = t.node(&c.sum.0, c.sum.1.clone(), Some(&last));
    }
    if detector {
        let mut ops = Vec::new();
        if opts.spectral.is_none() {
            ops.push(GlobalOp::BeerLambert);
        }
        if let Some(s) = opts.scatter {
            ops.push(GlobalOp::Scatter {
                spr: s.spr,
                sigma_px: s.width.pixels()?,
                source: s.source,
            });
        }
        if let Some(n) = opts.noise {
            ops.push(GlobalOp::Noise {
                photons_per_pixel: n.photons_per_pixel,
                electronic_sigma: n.electronic_sigma,
                seed: n.seed,
            });
        }
        if !exponential {
            // A pixel that counted no photon reads half a photon.
            let floor = opts
                .noise
                .map_or(1e-30, |n| (0.5 / n.photons_per_pixel) as f32);
            ops.push(GlobalOp::LineIntegral {
                floor: floor.max(1e-30),
            });
        }
        let f = GlobalFilter { ops, on: On::Auto };
        last = t.node("detector", DrrNode::GlobalFilter(f), Some(&last));
    } else if exponential && opts.spectral.is_none() {
        // Nothing asked for: keep the exponential as it was.
        let f = GlobalFilter {
            ops: vec![GlobalOp::BeerLambert],
            on: On::Auto,
        };
        last = t.node("exponential", DrrNode::GlobalFilter(f), Some(&last));
    }
    for (name, f) in c.tail {
        last = t.node(&name, DrrNode::GlobalFilter(f), Some(&last));
    }
    let _ = last;
    t.parse(graph)
}

/// The graph's HU conversion's μ_water (the first HuToMu's).
fn hu_mu(g: &DrrGraph) -> f32 {
    g.nodes()
        .find_map(|(_, n)| match &n.node {
            DrrNode::PreFilter(p) => p.ops.iter().find_map(|op| match op {
                PreOp::HuToMu { mu_water_per_mm } => Some(*mu_water_per_mm),
                _ => None,
            }),
            _ => None,
        })
        .unwrap_or(crate::volume::MU_WATER_PER_MM)
}
