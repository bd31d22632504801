//! The `drr` command line: render, devices, validate, bench, view, register (and under mpirun, render and
//! bench across the ranks). One module per subcommand; this file dispatches and turns errors
//! into exit statuses.

use std::process::ExitCode;

use clap::Parser;
use drr::DrrError;

mod args;
mod bench;
mod devices;
mod errors;
mod job;
#[cfg(feature = "mpi")]
mod mpi;
mod physics;
mod progress;
mod register;
mod render;
mod validate;
mod view;

use args::{Cli, Command};

/// Bad input in a flag (exit status 2); the message names the flag.
pub fn usage(m: impl Into<String>) -> DrrError {
    DrrError::usage(m)
}

/// Why a subcommand failed; [`exit_status`] maps it to the exit status.
pub enum Failure {
    /// Printed by `main` as `error: ...`.
    Drr(DrrError),
    /// Under mpirun: every rank has reported it already (`error: drr rank R of N: ...`).
    #[cfg(feature = "mpi")]
    Ranks(drr::cluster::ClusterError),
    /// `drr register` stopped without converging; it has said so (exit status 3).
    NotConverged,
}

impl From<DrrError> for Failure {
    fn from(e: DrrError) -> Self {
        Failure::Drr(e)
    }
}

/// The one place errors become exit statuses: bad input (flags, graph, scene or volume files,
/// ranks given different arguments: [`DrrError::is_bad_input`]) exits 2, as clap does for
/// malformed flags; failures while running (a device, a disk, a non-finite image) exit 1; a
/// registration that did not converge exits 3 (its result is written). (Under mpirun a rank that
/// stops answering ends the whole job with `MPI_Abort`, status 3: see `mpi.rs`.)
fn exit_status(failure: &Failure) -> ExitCode {
    let bad = match failure {
        Failure::NotConverged => return ExitCode::from(3),
        Failure::Drr(e) => e.is_bad_input(),
        #[cfg(feature = "mpi")]
        Failure::Ranks(e) => match e {
            drr::cluster::ClusterError::Local(e) => e.is_bad_input(),
            drr::cluster::ClusterError::Mismatch(_) => true,
            drr::cluster::ClusterError::Timeout { .. }
            | drr::cluster::ClusterError::Peer { .. }
            | drr::cluster::ClusterError::Protocol(_)
            | drr::cluster::ClusterError::Injected { .. } => false,
        },
    };
    if bad {
        ExitCode::from(2)
    } else {
        ExitCode::FAILURE
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Render(a) => render::render(a),
        Command::Devices => devices::devices().map_err(Failure::from),
        Command::Bench(a) => bench::bench(a),
        Command::Validate { graph } => validate::validate(graph).map_err(Failure::from),
        Command::View(a) => view::view(a).map_err(Failure::from),
        Command::Register(a) => register::register(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            match &failure {
                Failure::Drr(e) => eprintln!("error: {}", drr::render::Report(e)),
                #[cfg(feature = "mpi")]
                Failure::Ranks(_) => {}
                Failure::NotConverged => {}
            }
            exit_status(&failure)
        }
    }
}
