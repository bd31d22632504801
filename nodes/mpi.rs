//! MPI for [`crate::cluster`] (cargo feature `mpi`): rsmpi over the system's MPI (Open MPI).
//!
//! Only point-to-point messages are used, all of them non-blocking: an exchange posts its sends
//! (`MPI_Isend`) and polls for its receives (`MPI_Improbe` then `MPI_Mrecv`, so a message of any
//! size is received whole) and for the sends' completion (`MPI_Test`) until they are done or the
//! deadline passes. Blocking collectives could wait forever for a rank that died or hung; this
//! way the waiting rank names the missing one, and the caller ends the job with `MPI_Abort`.
//! The poll backs off from spinning to short sleeps, so ranks sharing cores (oversubscribed,
//! as in CI) leave them to the ranks that are rendering.

use std::time::{Duration, Instant};

use mpi::collective::CommunicatorCollectives;
use mpi::environment::Universe;
use mpi::point_to_point::{Destination, Source};
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::Equivalence;

use crate::cluster::{Missing, Transport};

/// Environment variables MPI launchers set (Open MPI's mpirun, PMIx, MPICH's hydra).
const LAUNCHER_VARS: &[&str] = &["OMPI_COMM_WORLD_SIZE", "PMIX_RANK", "PMI_SIZE", "PMI_RANK"];

/// Whether this process was started by an MPI launcher (`mpirun`, `mpiexec`).
pub fn launched() -> bool {
    LAUNCHER_VARS.iter().any(|v| std::env::var_os(v).is_some())
}

/// The ranks of `MPI_COMM_WORLD`.
pub struct MpiTransport {
    world: SimpleCommunicator,
    host: String,
}

/// Initialises MPI (the returned universe finalises it when dropped: keep it until the end,
/// and end with [`abort`] instead when a rank is missing).
pub fn init() -> Result<(Universe, MpiTransport), crate::DrrError> {
    let (universe, _) = mpi::initialize_with_threading(mpi::Threading::Funneled)
        .ok_or(crate::DrrError::MpiInitialised)?;
    let world = universe.world();
    let host = mpi::environment::processor_name().unwrap_or_else(|_| "?".into());
    Ok((universe, MpiTransport { world, host }))
}

/// Ends every rank of the job (`MPI_Abort`): for a rank that is gone or hung, whose peers would
/// otherwise wait for it in `MPI_Finalize`.
pub fn abort(code: i32) -> ! {
    SimpleCommunicator::world().abort(code)
}

/// Waits up to `timeout` for every rank to arrive here (a polled `MPI_Ibarrier`): lets every
/// rank say why it stops before the first one exits (mpirun then ends the others). False when
/// some rank did not come.
pub fn barrier(timeout: Duration) -> bool {
    let world = SimpleCommunicator::world();
    let deadline = Instant::now() + timeout;
    let mut req = world.immediate_barrier();
    let mut idle = 0;
    loop {
        match req.test() {
            Ok(_) => return true,
            Err(r) if Instant::now() >= deadline => {
                // SAFETY: a barrier request owns no buffer; the job is ending.
                let _ = unsafe { r.into_raw() };
                return false;
            }
            Err(r) => req = r,
        }
        backoff(&mut idle);
    }
}

fn backoff(idle: &mut u32) {
    *idle += 1;
    match *idle {
        0..=200 => std::hint::spin_loop(),
        201..=2000 => std::thread::yield_now(),
        n => std::thread::sleep(Duration::from_micros(if n < 5000 { 50 } else { 500 })),
    }
}

impl Transport for MpiTransport {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }

    fn size(&self) -> usize {
        self.world.size() as usize
    }

    fn host(&self) -> String {
        self.host.clone()
    }

    fn exchange(
        &self,
        tag: u32,
        sends: Vec<(usize, Vec<u8>)>,
        from: &[usize],
        deadline: Instant,
    ) -> Result<Vec<Vec<u8>>, Missing> {
        let tag = tag as mpi::Tag;
        let mut got: Vec<Option<Vec<u8>>> = vec![None; from.len()];
        let result = mpi::request::scope(|scope| {
            let mut pending: Vec<(usize, Option<_>)> = sends
                .iter()
                .map(|(to, bytes)| {
                    let p = self.world.process_at_rank(*to as mpi::Rank);
                    (*to, Some(p.immediate_send_with_tag(scope, &bytes[..], tag)))
                })
                .collect();
            let mut idle = 0u32;
            loop {
                let mut progressed = false;
                for (slot, &f) in got.iter_mut().zip(from) {
                    if slot.is_some() {
                        continue;
                    }
                    let p = self.world.process_at_rank(f as mpi::Rank);
                    if let Some((msg, status)) = p.immediate_matched_probe_with_tag(tag) {
                        let n = status.count(u8::equivalent_datatype()).max(0) as usize;
                        let mut buf = vec![0u8; n];
                        msg.matched_receive_into(&mut buf[..]);
                        *slot = Some(buf);
                        progressed = true;
                    }
                }
                for (_, req) in pending.iter_mut() {
                    if let Some(r) = req.take() {
                        match r.test() {
                            Ok(_) => progressed = true,
                            Err(r) => *req = Some(r),
                        }
                    }
                }
                let received = got.iter().all(Option::is_some);
                if received && pending.iter().all(|(_, r)| r.is_none()) {
                    return Ok(());
                }
                if Instant::now() >= deadline {
                    let missing = match got.iter().position(Option::is_none) {
                        Some(i) => Missing {
                            rank: from[i],
                            sending: false,
                        },
                        None => {
                            let to = pending
                                .iter()
                                .find(|(_, r)| r.is_some())
                                .map_or(0, |(to, _)| *to);
                            Missing {
                                rank: to,
                                sending: true,
                            }
                        }
                    };
                    // The job is ending (the caller aborts it): leave unfinished sends to MPI,
                    // with their buffers (leaked below), instead of waiting for them here.
                    for (_, req) in pending.iter_mut() {
                        if let Some(r) = req.take() {
                            // SAFETY: the request's buffer is never freed (forgotten below).
                            let _ = unsafe { r.into_raw() };
                        }
                    }
                    return Err(missing);
                }
                if progressed {
                    idle = 0;
                } else {
                    backoff(&mut idle);
                }
            }
        });
        match result {
            Ok(()) => Ok(got.into_iter().map(Option::unwrap_or_default).collect()),
            Err(m) => {
                std::mem::forget(sends);
                Err(m)
            }
        }
    }
}
