//! Point-to-point messages between ranks: the [`Transport`] trait, and ranks as threads of one
//! process ([`local_group`]) for tests. MPI's is `crate::mpi`.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;
use std::time::Instant;

use parking_lot::{Condvar, Mutex};

/// A peer that did not complete its part of an exchange in time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Missing {
    pub rank: usize,
    /// We were sending to it (else receiving from it).
    pub sending: bool,
}

/// Point-to-point messages between the ranks of a group.
pub trait Transport {
    fn rank(&self) -> usize;
    fn size(&self) -> usize;
    /// This process's host, for messages.
    fn host(&self) -> String;
    /// Sends every `(to, bytes)` and receives one message from each rank of `from` (in that
    /// order), all at once so that no order of sends and receives can deadlock, by `deadline`.
    /// Messages from one rank with one tag arrive in the order sent.
    fn exchange(
        &self,
        tag: u32,
        sends: Vec<(usize, Vec<u8>)>,
        from: &[usize],
        deadline: Instant,
    ) -> Result<Vec<Vec<u8>>, Missing>;
}

/// Messages waiting, by (sender, tag), in arrival order.
pub(super) type Queues = HashMap<(usize, u32), VecDeque<Vec<u8>>>;

pub(super) struct Mailbox {
    pub(super) queue: Mutex<Queues>,
    pub(super) arrived: Condvar,
}

/// Ranks as threads of one process (tests, and the transport-independent part of the design).
pub struct LocalTransport {
    rank: usize,
    boxes: Arc<Vec<Mailbox>>,
}

/// `n` connected ranks; hand one to each thread.
pub fn local_group(n: usize) -> Vec<LocalTransport> {
    let boxes: Arc<Vec<Mailbox>> = Arc::new(
        (0..n)
            .map(|_| Mailbox {
                queue: Mutex::new(HashMap::new()),
                arrived: Condvar::new(),
            })
            .collect(),
    );
    (0..n)
        .map(|rank| LocalTransport {
            rank,
            boxes: boxes.clone(),
        })
        .collect()
}

impl Transport for LocalTransport {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.boxes.len()
    }
    fn host(&self) -> String {
        format!("thread {}", self.rank)
    }
    fn exchange(
        &self,
        tag: u32,
        sends: Vec<(usize, Vec<u8>)>,
        from: &[usize],
        deadline: Instant,
    ) -> Result<Vec<Vec<u8>>, Missing> {
        for (to, bytes) in sends {
            let b = &self.boxes[to];
            b.queue
                .lock()
                .entry((self.rank, tag))
                .or_default()
                .push_back(bytes);
            b.arrived.notify_all();
        }
        let me = &self.boxes[self.rank];
        let mut out = Vec::with_capacity(from.len());
        for &f in from {
            let mut q = me.queue.lock();
            loop {
                if let Some(m) = q.get_mut(&(f, tag)).and_then(|v| v.pop_front()) {
                    out.push(m);
                    break;
                }
                if me.arrived.wait_until(&mut q, deadline).timed_out() {
                    return Err(Missing {
                        rank: f,
                        sending: false,
                    });
                }
            }
        }
        Ok(out)
    }
}
