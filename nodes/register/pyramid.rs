//! The volume pyramid: a registration's coarse stages render a volume whose voxels are averaged
//! `factor`³ into one (the `Downsample` pre-filter, run once when the bricks are uploaded), so
//! each candidate's rays take `factor` times fewer steps. [`super::Stage::level`] picks the
//! renderer (or device scorer) a stage draws with; this makes the graph of each level.

use super::registration::Stage;
use crate::render::{DrrError, DrrGraph};
use crate::scene::OptionsError;
use crate::vocab::{DrrNode, PreFilter, PreOp};

/// The most a volume pyramid averages (the bench's and the CLI's bound too).
pub const MAX_VOLUME_FACTOR: u32 = 16;

/// `graph` with its volume downsampled `factor` times along each axis before the march: a
/// `Downsample(factor)` at the end of its last pre-filter (where a Downsample must join any
/// earlier one), or in a pre-filter inserted after the split when it has none. Factor 1 leaves
/// the graph as it is.
pub fn downsampled(mut graph: DrrGraph, factor: u32) -> Result<DrrGraph, DrrError> {
    if factor <= 1 {
        return Ok(graph);
    }
    let ids: Vec<_> = graph.nodes().map(|(i, _)| i).collect();
    let mut split = None;
    let mut last = None;
    for &i in &ids {
        match &graph.node(i).node {
            DrrNode::PreFilter(_) => last = Some(i),
            DrrNode::Decompose(_) => split = Some(i),
            _ => {}
        }
    }
    let op = PreOp::Downsample { factor };
    match last {
        Some(i) => {
            if let DrrNode::PreFilter(p) = graph.node_mut(i) {
                p.ops.push(op);
            }
        }
        None => {
            let split = split.ok_or_else(|| {
                DrrError::usage("the graph has no Decompose node to put the volume pyramid after")
            })?;
            let node = DrrNode::PreFilter(PreFilter { ops: vec![op] });
            graph
                .splice_after(split, 0, "pyramid", node)
                .map_err(|source| OptionsError::Insert {
                    node: "pyramid",
                    source,
                })?;
        }
    }
    Ok(graph)
}

/// Why a volume pyramid does not fit its schedule.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PyramidError {
    #[error("{factors} factor(s) for {stages} stage(s); give one per stage")]
    Count { factors: usize, stages: usize },
    #[error("{factor}: a volume factor is 1 to {MAX_VOLUME_FACTOR}")]
    Factor { factor: u32 },
}

/// The volume pyramid given per stage (stage i marches the volume averaged `factors[i]`³ into
/// one, as `drr register --pyramid` and `drr.register(pyramid=)` take it): sets each stage's
/// level and returns the distinct factors finest first (the renderer of level k marches the
/// volume downsampled `levels[k]` times).
pub fn assign_levels(factors: &[u32], stages: &mut [Stage]) -> Result<Vec<u32>, PyramidError> {
    if factors.len() != stages.len() {
        return Err(PyramidError::Count {
            factors: factors.len(),
            stages: stages.len(),
        });
    }
    if let Some(&factor) = factors
        .iter()
        .find(|f| !(1..=MAX_VOLUME_FACTOR).contains(*f))
    {
        return Err(PyramidError::Factor { factor });
    }
    let mut levels = factors.to_vec();
    levels.sort_unstable();
    levels.dedup();
    for (stage, f) in stages.iter_mut().zip(factors) {
        stage.level = levels.iter().position(|l| l == f).unwrap_or(0);
    }
    Ok(levels)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ops(graph: &DrrGraph) -> Vec<Vec<PreOp>> {
        graph
            .nodes()
            .filter_map(|(_, n)| match &n.node {
                DrrNode::PreFilter(p) => Some(p.ops.clone()),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn each_stage_gets_the_level_of_its_factor() {
        let mut stages = super::super::Stage::default_schedule();
        stages.push(stages[1]);
        assert_eq!(assign_levels(&[4, 1, 2], &mut stages), Ok(vec![1, 2, 4]));
        let levels: Vec<usize> = stages.iter().map(|s| s.level).collect();
        assert_eq!(levels, vec![2, 0, 1]);
        assert_eq!(
            assign_levels(&[2], &mut stages).unwrap_err().to_string(),
            "1 factor(s) for 3 stage(s); give one per stage"
        );
        assert_eq!(
            assign_levels(&[2, 0, 1], &mut stages),
            Err(PyramidError::Factor { factor: 0 })
        );
    }

    #[test]
    fn the_downsample_joins_the_pre_filter_or_gets_its_own() {
        let g = crate::parse_graph("default", crate::DEFAULT_GRAPH).unwrap();
        let g = downsampled(g, 2).unwrap();
        let got = ops(&g);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].last(), Some(&PreOp::Downsample { factor: 2 }));
        let bare = crate::parse_graph(
            "bare",
            r#"(version: 1, nodes: {
                "split": Decompose(),
                "march": RayMarch(model: Trilinear, step_voxels: 1.0),
                "sum": Composite(),
            }, edges: [("split", "march"), ("march", "sum")])"#,
        )
        .unwrap();
        let g = downsampled(bare, 4).unwrap();
        assert_eq!(ops(&g), vec![vec![PreOp::Downsample { factor: 4 }]]);
        let same = downsampled(crate::parse_graph("d", crate::DEFAULT_GRAPH).unwrap(), 1).unwrap();
        assert_eq!(ops(&same)[0].len(), 1);
    }
}
