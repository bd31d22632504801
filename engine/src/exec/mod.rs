//! Running plans: the [`Executor`] (worker threads that enqueue commands on the devices'
//! queues and run host commands), the [`Session`] (a plan with its resources and setup done,
//! rendering frames), and what they report ([`Frame`], [`CommandRecord`], [`RunError`]).

mod executor;
mod records;
mod session;

pub use executor::Executor;
pub use records::{CommandRecord, Frame, RunError};
pub use session::Session;
