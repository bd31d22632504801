//! `drr validate`: checks a graph file and prints its plan on this machine's devices.

use std::sync::Arc;

use drr::engine::backend::sim::SimDevice;
use drr::{DrrError, phantom};

pub fn validate(path: &std::path::Path) -> Result<(), DrrError> {
    let graph = drr::load_graph(path)?;
    println!("{graph}");
    // The plan on this machine's devices, for the default phantom and detector.
    let devices = match drr::engine::backend::opencl::probe() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("note: {e}; planning on the CPU reference");
            drr::open_simulated(vec![SimDevice::cpu("CPU reference")])
                .devices()
                .to_vec()
        }
    };
    let subject = drr::vocab::Subject {
        volume: Arc::new(phantom::thorax([64, 64, 40])),
        detector: [512, 512],
    };
    let plan = drr::engine::Plan::build(&graph, &devices, &vec![1.0; devices.len()], &subject)?;
    println!("{plan}");
    println!("ok: {} is valid", path.display());
    Ok(())
}
