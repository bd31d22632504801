//! Host staging: where a resource is read from a place that cannot reach it (the host from a
//! device, a device from the host, a device of another context), the plan gets a visible
//! `stage[...]` instance that copies it there. OpenCL events cannot be waited on across
//! contexts, so a crossing goes down to the host and up again, both steps in the plan.

use super::builder::Builder;
use super::{Instance, InstanceKind, PlanError, plan_err};
use crate::device::Placement;
use crate::mem::{MemDesc, ResourceId};
use crate::node::{Stage, Vocabulary};

impl<V: Vocabulary> Builder<'_, V> {
    /// A resource with `res`'s contents that commands at `at` can access, staging through the
    /// host when `res` lives elsewhere. Memoised so a fan-out stages once.
    pub fn reach(&mut self, res: ResourceId, at: Placement) -> Result<ResourceId, PlanError> {
        let home = self.resources[res.0].placement;
        let reachable = match (home, at) {
            (Placement::Host, Placement::Host) => true,
            (Placement::Device(_), Placement::Device(_)) => self.context(home) == self.context(at),
            _ => false,
        };
        if reachable {
            return Ok(res);
        }
        if let Some(&r) = self.staged.get(&(res, at)) {
            return Ok(r);
        }
        let desc = self.resources[res.0].desc;
        let label = self.resources[res.0].label.clone();
        if desc.is_image() {
            return Err(plan_err(
                &label,
                "a 3D image cannot be staged between contexts",
            ));
        }
        let stage = self.written_in[res.0];
        let out = match (home, at) {
            // Device to host: a download on the producing device's transfer queue.
            (Placement::Device(d), Placement::Host) => self.stage(
                res,
                Placement::Device(d),
                Placement::Host,
                &label,
                desc,
                stage,
            ),
            // Host to device: an upload on the consuming device.
            (Placement::Host, Placement::Device(d)) => {
                self.stage(res, Placement::Device(d), at, &label, desc, stage)
            }
            // Across contexts: down to the host, then up, both visible in the plan.
            (Placement::Device(_), Placement::Device(_)) => {
                let host = self.reach(res, Placement::Host)?;
                return self.reach(host, at);
            }
            (Placement::Host, Placement::Host) => unreachable!(),
        };
        self.staged.insert((res, at), out);
        Ok(out)
    }

    /// A `stage[label->where]` instance on `runs_on` copying `src` into a new resource at
    /// `dst_at`, written in the same stage as `src`.
    fn stage(
        &mut self,
        src: ResourceId,
        runs_on: Placement,
        dst_at: Placement,
        label: &str,
        desc: MemDesc,
        stage: Stage,
    ) -> ResourceId {
        let where_to = match dst_at {
            Placement::Host => "host".to_string(),
            Placement::Device(d) => self
                .devices
                .iter()
                .find(|i| i.id == d)
                .map_or("?".into(), |i| i.label()),
        };
        let inst_label = format!("stage[{label}->{where_to}]");
        let dst = self.add_resource(format!("{inst_label}.out"), dst_at, desc, stage);
        self.instances.push(Instance {
            label: inst_label,
            kind: InstanceKind::Stage,
            node_kind: "Stage",
            part: None,
            placement: runs_on,
            inputs: vec![vec![src]],
            outputs: vec![dst],
            scratch: Vec::new(),
            host_scratch: Vec::new(),
            compute_lane: 0,
            revised_part: None,
            note: None,
        });
        dst
    }
}
