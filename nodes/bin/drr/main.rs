//! The `drr` command line: render, devices, validate, bench, view (and under mpirun, render and
//! bench across the ranks). One module per subcommand; this file dispatches and turns errors
//! into exit statuses.

use std::process::ExitCode;

use clap::Parser;
use drr::DrrError;

mod args;
mod bench;
mod devices;
mod job;
#[cfg(feature = "mpi")]
mod mpi;
mod progress;
mod render;
mod validate;
mod view;

use args::{Cli, Command};

/// Bad input: a flag, file or value the user can fix (exit status 2).
pub fn usage(m: impl Into<String>) -> DrrError {
    DrrError::Invalid(m.into())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Render(a) => render::render(a),
        Command::Devices => devices::devices(),
        Command::Bench(a) => bench::bench(a),
        Command::Validate { graph } => validate::validate(graph),
        Command::View(a) => view::view(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            // Bad input (flags, graph, scene or volume files) exits 2, as clap does for
            // malformed flags; failures while running exit 1.
            match e {
                DrrError::Graph(_) | DrrError::Invalid(_) | DrrError::Volume(_) => {
                    ExitCode::from(2)
                }
                _ => ExitCode::FAILURE,
            }
        }
    }
}
