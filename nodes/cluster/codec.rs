//! The bytes of cluster messages: a header and a body, or the failure a rank reports; pixels
//! as little-endian f32; and every rank's bytes packed into one message.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::error::ClusterError;
use crate::render::DrrError;

/// Why a rank cannot go on, as it tells the others.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct Failure {
    pub(super) rank: usize,
    pub(super) host: String,
    pub(super) message: String,
}

impl Failure {
    pub(super) fn error(&self, me: usize, local: &mut Option<DrrError>) -> ClusterError {
        match (self.rank == me, local.take()) {
            (true, Some(e)) => ClusterError::Local(e),
            _ => ClusterError::Peer {
                rank: self.rank,
                host: self.host.clone(),
                message: self.message.clone(),
            },
        }
    }
}

pub(super) const OK: u8 = 0;
pub(super) const FAILED: u8 = 1;

/// `[OK][header length u32 LE][header JSON][body]` or `[FAILED][Failure JSON]`.
pub(super) fn encode<H: Serialize>(header: &H, body: &[u8]) -> Vec<u8> {
    let h = serde_json::to_vec(header).expect("headers serialise");
    let mut out = Vec::with_capacity(5 + h.len() + body.len());
    out.push(OK);
    out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(body);
    out
}

pub(super) fn encode_failed(f: &Failure) -> Vec<u8> {
    let mut out = vec![FAILED];
    out.extend(serde_json::to_vec(f).expect("failures serialise"));
    out
}

/// A message: its header and body, or the failure it reports.
pub(super) fn decode<H: DeserializeOwned>(
    bytes: &[u8],
) -> Result<Result<(H, &[u8]), Failure>, ClusterError> {
    let bad = |m: String| ClusterError::Protocol(m);
    match bytes.first() {
        Some(&OK) if bytes.len() >= 5 => {
            let n = u32::from_le_bytes([bytes[1], bytes[2], bytes[3], bytes[4]]) as usize;
            let h = bytes
                .get(5..5 + n)
                .ok_or_else(|| bad("truncated header".into()))?;
            let header = serde_json::from_slice(h).map_err(|e| bad(format!("header: {e}")))?;
            Ok(Ok((header, &bytes[5 + n..])))
        }
        Some(&FAILED) => Ok(Err(
            serde_json::from_slice(&bytes[1..]).map_err(|e| bad(format!("failure: {e}")))?
        )),
        _ => Err(bad(format!("unknown message of {} bytes", bytes.len()))),
    }
}

pub(super) fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

pub(super) fn f32_bytes(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

pub(super) fn unpack(packed: &[u8]) -> Option<Vec<Vec<u8>>> {
    let n = u32::from_le_bytes(packed.get(..4)?.try_into().ok()?) as usize;
    let mut lens = Vec::with_capacity(n);
    for k in 0..n {
        let at = 4 + 8 * k;
        lens.push(u64::from_le_bytes(packed.get(at..at + 8)?.try_into().ok()?) as usize);
    }
    let mut at = 4 + 8 * n;
    let mut out = Vec::with_capacity(n);
    for l in lens {
        out.push(packed.get(at..at + l)?.to_vec());
        at += l;
    }
    Some(out)
}
