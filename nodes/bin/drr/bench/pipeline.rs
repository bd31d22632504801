//! The benchmark's pipeline as typed nodes, made a graph by [`GraphBuilder`]: HU -> mu (and
//! downsampling) once per brick, one march, the tiles added as the layout says.

use drr::brick::Model;
use drr::graph_builder::GraphBuilder;
use drr::vocab::{
    Composite, Decompose, DrrNode, Policy, PreFilter, PreOp, RayMarch, Sampler, Storage,
};
use drr::{DrrError, DrrGraph};

use super::options::{BenchOptions, Layout, MU_WATER};

/// One benchmark pipeline.
#[derive(Clone, Debug)]
pub struct Pipeline {
    pub policy: Policy,
    pub model: Model,
    pub step_voxels: f32,
    pub storage: Storage,
    /// The volume is in HU: convert it to attenuation (1/mm) per brick first.
    pub hu: bool,
    pub layout: Layout,
}

impl Pipeline {
    /// The throughput section's pipeline under `policy`, as the options set it.
    pub fn throughput(policy: Policy, opts: &BenchOptions) -> Pipeline {
        Pipeline {
            policy,
            model: opts.model,
            step_voxels: opts.step_voxels,
            storage: opts.storage,
            hu: true,
            layout: opts.layout.clone(),
        }
    }

    /// A march on one scene, laid out as by default (`Auto` policy, one brick per device).
    pub fn march(model: Model, step_voxels: f32, storage: Storage, hu: bool) -> Pipeline {
        Pipeline {
            policy: Policy::Auto,
            model,
            step_voxels,
            storage,
            hu,
            layout: Layout::default(),
        }
    }

    /// The graph, validated as a graph file would be.
    pub fn graph(&self) -> Result<DrrGraph, DrrError> {
        let mut ops = Vec::new();
        if self.hu {
            ops.push(PreOp::HuToMu {
                mu_water_per_mm: MU_WATER as f32,
            });
        }
        if self.layout.downsample > 1 {
            ops.push(PreOp::Downsample {
                factor: self.layout.downsample,
            });
        }
        let mut g = GraphBuilder::new();
        let mut last = g.node(
            "split",
            DrrNode::Decompose(Decompose {
                policy: self.policy,
                bricks_per_device: self.layout.bricks_per_device,
                ..Decompose::default()
            }),
        );
        if !ops.is_empty() {
            last = g.after(last, "mu", DrrNode::PreFilter(PreFilter { ops }));
        }
        let march = g.after(
            last,
            "march",
            DrrNode::RayMarch(RayMarch {
                model: self.model,
                step_voxels: self.step_voxels,
                sampler: Sampler::Auto,
                storage: self.storage,
                ..RayMarch::default()
            }),
        );
        g.after(
            march,
            "sum",
            DrrNode::Composite(Composite {
                on: self.layout.composite.clone(),
            }),
        );
        Ok(g.build("bench")?)
    }
}
