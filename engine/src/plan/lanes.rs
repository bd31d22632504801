//! Compute lanes: the parts of each device take its compute queues in turn (in part order), so
//! one part's chain stays on one in-order queue while the next part's runs beside it. Whole
//! instances and staging run on lane 0.

use std::collections::HashMap;

use super::Instance;
use crate::device::{DeviceId, DeviceInfo, Placement};
use crate::node::{Part, Vocabulary};

/// The devices as the plan sees them: with `compute_queues` each (the graph's placement asks
/// for them), else as the backend gave them.
pub(super) fn with_compute_queues(
    devices: &[DeviceInfo],
    compute_queues: Option<u8>,
) -> Vec<DeviceInfo> {
    devices
        .iter()
        .map(|d| DeviceInfo {
            compute_queues: compute_queues.unwrap_or(d.compute_queues),
            ..d.clone()
        })
        .collect()
}

/// Each part's rank among the parts on its device.
fn ordinals<V: Vocabulary>(parts: &[Part<V>]) -> Vec<usize> {
    let mut seen: HashMap<DeviceId, usize> = HashMap::new();
    parts
        .iter()
        .map(|part| {
            let k = seen.entry(part.device).or_insert(0);
            *k += 1;
            *k - 1
        })
        .collect()
}

/// Sets `compute_lane` of every per-part instance on a device: its part's rank modulo the
/// device's compute queues.
pub(super) fn assign_compute_lanes<V: Vocabulary>(
    parts: &[Part<V>],
    devices: &[DeviceInfo],
    instances: &mut [Instance<V>],
) {
    let ordinal = ordinals(parts);
    for inst in instances {
        if let (Some(p), Placement::Device(d)) = (inst.part, inst.placement) {
            let queues = devices
                .iter()
                .find(|i| i.id == d)
                .map_or(1, |i| i.compute_queues.max(1));
            inst.compute_lane = (ordinal.get(p).copied().unwrap_or(0) % queues as usize) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_count_per_device() {
        let parts: Vec<Part<()>> = [0, 1, 0, 1, 0]
            .into_iter()
            .map(|d| Part {
                device: DeviceId(d),
                info: (),
                summary: String::new(),
            })
            .collect();
        assert_eq!(ordinals(&parts), [0, 0, 1, 1, 2]);
    }
}
