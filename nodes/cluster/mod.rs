//! Sort-last rendering across processes: several workstations, each an MPI rank (`mpi.rs`), or
//! threads in one process for tests ([`local_group`]).
//!
//! Every rank opens and calibrates its own devices; the ranks exchange a summary of them, and
//! each computes the same brick layout over all ranks' devices (the graph's policy, now across
//! hosts: a [`SharedSplit`](drr_engine::SharedSplit)). A rank plans, reads and uploads only its
//! own bricks, which stay resident across frames. Each frame it renders the partial image of
//! its bricks (its tiles composited, without the global filter); the partial images are summed
//! across ranks and rank 0 runs the global filter on the sum.
//!
//! Compositing is a sum over the image's rows cut into bands, each band owned by a rank:
//! [`Compositing::DirectSend`] gives every rank a band, [`Compositing::Gather`] gives rank 0 the
//! one band. Every rank sends each owner the bounding rectangle of its non-zero pixels in the
//! owner's band; the owner adds the rectangles in rank order and sends its band to rank 0.
//! Every pixel is the sum `((0 + P0) + P1) + ...` of the ranks' partial images in rank order,
//! whatever the scheme and whatever arrives first, so results are reproducible. A rank's
//! bricks are consecutive in the layout (devices are ordered rank by rank), so with one brick
//! per rank the image equals the single-process one bit for bit; with several bricks on a rank
//! the sums are grouped differently, which changes the last bits (float addition is not
//! associative): within (k - 1) 2^-24 of the pixel for k bricks on the ray.
//!
//! Every wait has a deadline: a rank that does not answer in time is named in a
//! [`ClusterError::Timeout`], never waited for forever. A rank that fails says so in its next
//! message, and every rank reports it ([`ClusterError::Peer`]) at the same step.

//!
//! | file | job |
//! |---|---|
//! | `transport.rs` | point-to-point messages ([`Transport`]); ranks as threads ([`local_group`]) |
//! | `codec.rs` | message bytes: header and body, or a rank's failure |
//! | `comm.rs` | collectives with deadlines ([`Comm`]) |
//! | `layout.rs` | device summaries, the brick split over every rank, the graphs a rank runs |
//! | `finish.rs` | rank 0's global filters on the summed image |
//! | `bands.rs` | compositing in bands of rows, and what a frame cost ([`CompositeStats`]) |
//! | `fault.rs` | the test hook that makes a rank fail, hang or exit ([`Fault`]) |
//! | `renderer.rs` | [`ClusterRenderer`]: the setup over every rank |
//! | `frame.rs` | a frame across the ranks, step by step |
//! | `trace.rs` | one Perfetto trace of every rank |

mod bands;
mod codec;
mod comm;
mod error;
mod fault;
mod finish;
mod frame;
mod layout;
mod renderer;
mod trace;
mod transport;

pub use bands::{CompositeStats, Compositing};
pub use comm::{Comm, SETUP_TIMEOUT};
pub use error::ClusterError;
pub use fault::{Fault, FaultKind};
pub use layout::{RankGraphs, RankInfo, check_linear, rank_graphs};
pub use renderer::{ClusterFrame, ClusterRenderer, ClusterSetup, ClusterVolume};
pub use transport::{LocalTransport, Missing, Transport, local_group};
