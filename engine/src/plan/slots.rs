//! Streaming slots: when the parts do not fit, each device holds `slots` of them at a time and
//! its parts take the slots in turn, sharing the resources setup writes (the brick, its
//! scratch) with the parts before them in the same slot.

use super::builder::Builder;
use super::{PlanError, plan_err};
use crate::device::{DeviceId, Placement};
use crate::mem::{MemDesc, ResourceId};
use crate::node::{Part, Stage, Vocabulary};

/// A resource shared by the parts of one slot: (node index, output `out{k}` or
/// `scratch.{name}`, device, slot).
pub(super) type SlotKey = (usize, String, DeviceId, usize);

/// The slot part `p` takes: its rank among the parts on its device, modulo the slots.
pub(super) fn slot_of<V: Vocabulary>(parts: &[Part<V>], p: usize, slots: usize) -> usize {
    parts[..p]
        .iter()
        .filter(|q| q.device == parts[p].device)
        .count()
        % slots.max(1)
}

impl<V: Vocabulary> Builder<'_, V> {
    /// A resource for a streamed part: the slot's, grown to fit, or a new one.
    pub fn slot_resource(
        &mut self,
        key: SlotKey,
        label: String,
        placement: Placement,
        desc: MemDesc,
        stage: Stage,
    ) -> Result<ResourceId, PlanError> {
        if let Some(&r) = self.slots.get(&key) {
            let have = &mut self.resources[r.0].desc;
            match (*have, desc) {
                (MemDesc::Buffer { bytes: a }, MemDesc::Buffer { bytes: b }) => {
                    *have = MemDesc::Buffer { bytes: a.max(b) }
                }
                (a, b) if a == b => {}
                _ => {
                    return Err(plan_err(
                        &label,
                        "streamed parts in one slot need equal 3D images",
                    ));
                }
            }
            return Ok(r);
        }
        let r = self.add_resource(format!("{label}@slot{}", key.3), placement, desc, stage);
        self.slots.insert(key, r);
        Ok(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::DeviceInfo;

    fn part(device: usize) -> Part<()> {
        Part {
            device: DeviceId(device),
            info: (),
            summary: String::new(),
        }
    }

    #[test]
    fn a_devices_parts_take_its_slots_in_turn() {
        let parts: Vec<Part<()>> = [0, 1, 0, 0, 1, 0].into_iter().map(part).collect();
        let slots: Vec<usize> = (0..parts.len()).map(|p| slot_of(&parts, p, 2)).collect();
        assert_eq!(slots, [0, 0, 1, 0, 1, 1]);
        assert_eq!(slot_of(&parts, 5, 0), 0, "no slots counts as one");
    }

    #[test]
    fn a_slot_grows_to_its_largest_buffer() {
        let devices: Vec<DeviceInfo> = Vec::new();
        let mut b = Builder::<()>::new(&devices);
        let at = Placement::Device(DeviceId(0));
        let key = |slot| (3, "out0".to_string(), DeviceId(0), slot);
        let buf = |bytes| MemDesc::Buffer { bytes };
        let a = b
            .slot_resource(key(0), "x[0].out".into(), at, buf(10), Stage::Setup)
            .unwrap();
        let c = b
            .slot_resource(key(0), "x[2].out".into(), at, buf(30), Stage::Setup)
            .unwrap();
        let other = b
            .slot_resource(key(1), "x[1].out".into(), at, buf(20), Stage::Setup)
            .unwrap();
        assert_eq!(a, c);
        assert_ne!(a, other);
        assert_eq!(b.resources[a.0].desc, buf(30));
        assert_eq!(b.resources[a.0].label, "x[0].out@slot0");
        assert_eq!(b.resources[other.0].label, "x[1].out@slot1");
    }
}
