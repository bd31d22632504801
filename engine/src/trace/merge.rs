//! One trace from several processes' Chrome traces (for example MPI ranks).

use serde_json::{Value, json};

/// Process ids of part `k` of a merged trace start here.
const MERGE_PID_STRIDE: u64 = 1000;

/// Merges Chrome traces of several processes (for example MPI ranks) into one: part `k`'s
/// processes become a group of their own, their pids moved to `(k + 1) * 1000 + pid`, their
/// names prefixed by the part's label and sorted after the earlier parts'; its timestamps move
/// by `shift_ns` (onto a common clock) and its flow ids stay distinct. Each part's `otherData`
/// is kept under `otherData.parts`.
pub fn merge_chrome(parts: &[(String, i64, Value)]) -> Value {
    let mut out: Vec<Value> = Vec::new();
    let mut other_parts = Vec::new();
    for (k, (label, shift_ns, trace)) in parts.iter().enumerate() {
        let base = (k as u64 + 1) * MERGE_PID_STRIDE;
        let shift_us = *shift_ns as f64 / 1000.0;
        for e in trace["traceEvents"].as_array().into_iter().flatten() {
            let mut e = e.clone();
            if let Some(pid) = e["pid"].as_u64() {
                e["pid"] = json!(base + pid);
            }
            if let Some(ts) = e["ts"].as_f64() {
                e["ts"] = json!(ts + shift_us);
            }
            if let Some(id) = e["id"].as_u64() {
                e["id"] = json!(((k as u64) << 40) | id);
            }
            if e["ph"] == "M" {
                match e["name"].as_str() {
                    Some("process_name") => {
                        let name = e["args"]["name"].as_str().unwrap_or("").to_string();
                        e["args"]["name"] = json!(format!("{label}: {name}"));
                    }
                    Some("process_sort_index") => {
                        let i = e["args"]["sort_index"].as_u64().unwrap_or(0);
                        e["args"]["sort_index"] = json!(base + i);
                    }
                    _ => {}
                }
            }
            out.push(e);
        }
        other_parts
            .push(json!({"label": label, "shift_ns": shift_ns, "otherData": trace["otherData"]}));
    }
    json!({
        "traceEvents": out,
        "displayTimeUnit": "ns",
        "otherData": {"generator": "drr-engine merged trace", "parts": other_parts},
    })
}
