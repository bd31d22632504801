//! Every file in graphs/ parses, validates, plans and renders a non-empty image.

use crate::common::*;

use std::sync::Arc;

use drr::{ConeBeam, Renderer};

fn graph_files() -> Vec<std::path::PathBuf> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "ron"))
        .collect();
    files.sort();
    assert!(files.len() >= 2, "graphs/ must hold at least two graphs");
    files
}

fn render_all<B: drr::engine::Backend>(exec: &drr::engine::Executor<B>) {
    let vol = Arc::new(drr::phantom::thorax([40, 40, 32]));
    let view = ConeBeam {
        dim: [48, 48],
        gantry_angle_deg: 90.0,
        ..ConeBeam::default()
    };
    for path in graph_files() {
        let graph = Arc::new(drr::load_graph(&path).unwrap_or_else(|e| panic!("{e}")));
        let mut r = Renderer::new(exec, graph, vol.clone(), view.dim)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let img = r
            .render(&view.projection())
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!((img.rows, img.cols), (48, 48));
        let nonzero = img.data.iter().filter(|v| **v != 0.0).count();
        assert!(
            nonzero > 100,
            "{}: only {nonzero} non-zero pixels",
            path.display()
        );
    }
}

#[test]
fn every_graph_renders_on_the_cpu_reference() {
    render_all(&sim(2));
}

#[test]
fn every_graph_renders_on_opencl() {
    if let Some(exec) = opencl() {
        render_all(&exec);
    }
}

#[test]
fn the_default_graph_is_the_embedded_one() {
    let file = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/default.ron"),
    )
    .unwrap();
    assert_eq!(file, drr::DEFAULT_GRAPH);
}
