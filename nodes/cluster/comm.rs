//! Collectives with deadlines over a [`Transport`].

use std::time::{Duration, Instant};

use serde::Serialize;
use serde::de::DeserializeOwned;

use super::codec::{Failure, decode, encode, encode_failed, unpack};
use super::error::ClusterError;
use super::transport::Transport;
use crate::render::DrrError;

/// Collective operations over a [`Transport`], each with a deadline; every rank calls them in
/// the same order (each takes the next tag).
pub struct Comm<T: Transport> {
    t: T,
    pub timeout: Duration,
    tag: u32,
    host: String,
}

impl<T: Transport> Comm<T> {
    pub fn new(t: T, timeout: Duration) -> Comm<T> {
        let host = t.host();
        Comm {
            t,
            timeout,
            tag: 0,
            host,
        }
    }
    pub fn rank(&self) -> usize {
        self.t.rank()
    }
    pub fn size(&self) -> usize {
        self.t.size()
    }
    pub fn host(&self) -> &str {
        &self.host
    }
    pub fn transport(&self) -> &T {
        &self.t
    }

    pub(super) fn next_tag(&mut self) -> u32 {
        // MPI guarantees tags up to 32767.
        self.tag = self.tag % 32000 + 1;
        self.tag
    }

    pub(super) fn failure(&self, message: impl Into<String>) -> Failure {
        Failure {
            rank: self.rank(),
            host: self.host.clone(),
            message: message.into(),
        }
    }

    pub(super) fn exchange(
        &self,
        tag: u32,
        sends: Vec<(usize, Vec<u8>)>,
        from: &[usize],
        timeout: Duration,
        what: &str,
    ) -> Result<Vec<Vec<u8>>, ClusterError> {
        self.t
            .exchange(tag, sends, from, Instant::now() + timeout)
            .map_err(|m| ClusterError::Timeout {
                rank: m.rank,
                what: what.to_string(),
                secs: timeout.as_secs_f64(),
            })
    }

    /// Every rank's bytes at every rank, in rank order (gathered at rank 0, then broadcast).
    /// Rank 0 waits `timeout` for each rank; the others wait twice as long for rank 0, so that
    /// a missing rank is named by rank 0 rather than rank 0 by everyone.
    pub fn all_gather(
        &mut self,
        mine: Vec<u8>,
        timeout: Duration,
        what: &str,
    ) -> Result<Vec<Vec<u8>>, ClusterError> {
        let (tag, me, n) = (self.next_tag(), self.rank(), self.size());
        if me == 0 {
            let others: Vec<usize> = (1..n).collect();
            let mut all = vec![mine];
            all.extend(self.exchange(tag, Vec::new(), &others, timeout, what)?);
            let mut packed = Vec::new();
            packed.extend_from_slice(&(n as u32).to_le_bytes());
            for m in &all {
                packed.extend_from_slice(&(m.len() as u64).to_le_bytes());
            }
            for m in &all {
                packed.extend_from_slice(m);
            }
            self.exchange(
                tag,
                (1..n).map(|r| (r, packed.clone())).collect(),
                &[],
                timeout,
                what,
            )?;
            Ok(all)
        } else {
            self.exchange(tag, vec![(0, mine)], &[], timeout, what)?;
            let packed = self
                .exchange(tag, Vec::new(), &[0], 2 * timeout, what)?
                .remove(0);
            unpack(&packed).ok_or_else(|| ClusterError::Protocol("a malformed all-gather".into()))
        }
    }

    /// Every rank's `Ok` value, or the first failure (by rank): every rank learns it at once.
    /// A failure of this rank comes back as `local` when given.
    pub(super) fn all_gather_result<H: Serialize + DeserializeOwned>(
        &mut self,
        mine: Result<&H, String>,
        local: &mut Option<DrrError>,
        timeout: Duration,
        what: &str,
    ) -> Result<Vec<H>, ClusterError> {
        let bytes = match mine {
            Ok(h) => encode(h, &[]),
            Err(m) => encode_failed(&self.failure(m)),
        };
        let all = self.all_gather(bytes, timeout, what)?;
        let mut out = Vec::with_capacity(all.len());
        for b in &all {
            match decode::<H>(b)? {
                Ok((h, _)) => out.push(h),
                Err(f) => return Err(f.error(self.rank(), local)),
            }
        }
        Ok(out)
    }

    /// A barrier that carries each rank's outcome: Ok when every rank is, else every rank gets
    /// the first failure (this rank's own error back as it was).
    pub fn agree<V>(&mut self, mine: Result<V, DrrError>, what: &str) -> Result<V, ClusterError> {
        let (ok, mut local) = match mine {
            Ok(v) => (Some(v), None),
            Err(e) => (None, Some(e)),
        };
        let msg = local.as_ref().map(|e| e.to_string());
        let r = self.all_gather_result(
            msg.map_or(Ok(&()), Err),
            &mut local,
            self.timeout.max(SETUP_TIMEOUT),
            what,
        );
        r?;
        ok.ok_or_else(|| ClusterError::Protocol("a failure no rank reported".into()))
    }

    /// Each rank's clock offset to rank 0's (`rank0_ns = rank_ns + offset`), measured at rank
    /// 0 by ping-pong (Cristian's method: the round trip with the shortest time bounds the
    /// error by half of it). Rank 0 gets every offset and its error bound; the others get
    /// empty lists.
    pub(super) fn clock_offsets(
        &mut self,
        now: &dyn Fn() -> u64,
    ) -> Result<Vec<(i64, u64)>, ClusterError> {
        const ROUNDS: usize = 5;
        let (tag, me, n) = (self.next_tag(), self.rank(), self.size());
        let what = "measuring clock offsets";
        let t = self.timeout.max(SETUP_TIMEOUT);
        if me == 0 {
            let mut out = vec![(0i64, 0u64)];
            for r in 1..n {
                let mut best: Option<(u64, i64)> = None;
                for _ in 0..ROUNDS {
                    let t0 = now();
                    let reply = self
                        .exchange(tag, vec![(r, Vec::new())], &[r], t, what)?
                        .remove(0);
                    let t1 = now();
                    let theirs = u64::from_le_bytes(
                        reply
                            .get(..8)
                            .and_then(|b| b.try_into().ok())
                            .unwrap_or([0; 8]),
                    );
                    let rtt = t1.saturating_sub(t0);
                    let offset = ((t0 as i128 + t1 as i128) / 2 - theirs as i128) as i64;
                    if best.is_none_or(|(b, _)| rtt < b) {
                        best = Some((rtt, offset));
                    }
                }
                let (rtt, offset) = best.expect("rounds");
                out.push((offset, rtt / 2));
            }
            Ok(out)
        } else {
            for _ in 0..ROUNDS {
                self.exchange(tag, Vec::new(), &[0], 2 * t, what)?;
                self.exchange(tag, vec![(0, now().to_le_bytes().to_vec())], &[], t, what)?;
            }
            Ok(Vec::new())
        }
    }
}

/// Setup steps (reading, uploading, calibrating) wait at least this long for the slowest rank.
pub const SETUP_TIMEOUT: Duration = Duration::from_secs(600);
