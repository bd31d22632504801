//! Where an instance runs: a per-part instance on its part's device; a whole node where it
//! asks (the host, a device chosen by a selector, or where most of its inputs are).

use super::{PlanError, plan_err};
use crate::device::{DeviceId, DeviceInfo, Placement};
use crate::node::{DeviceSelector, PlacementRequest};

/// The placement of an instance of a node named `name` asking for `request`: on `part_device`
/// for a part, else as requested; `inputs` are where its inputs live, for
/// [`PlacementRequest::WithInputs`].
pub(super) fn place_instance(
    name: &str,
    request: PlacementRequest,
    part_device: Option<DeviceId>,
    inputs: impl Iterator<Item = Placement>,
    devices: &[DeviceInfo],
) -> Result<Placement, PlanError> {
    Ok(match part_device {
        Some(d) => Placement::Device(d),
        None => match request {
            PlacementRequest::WithInputs => with_inputs(inputs),
            req => resolve_placement(&req, devices).map_err(|e| plan_err(name, e))?,
        },
    })
}

/// Where a [`PlacementRequest::WithInputs`] node runs: where most of its inputs are, if that
/// is one device holding more of them than anywhere else (the rest are staged to it); on the
/// host otherwise.
fn with_inputs(inputs: impl Iterator<Item = Placement>) -> Placement {
    let mut count: std::collections::HashMap<Placement, usize> = Default::default();
    for p in inputs {
        *count.entry(p).or_default() += 1;
    }
    let most = count.values().copied().max().unwrap_or(0);
    let mut top = count.iter().filter(|(_, n)| **n == most).map(|(p, _)| *p);
    match (top.next(), top.next()) {
        (Some(p @ Placement::Device(_)), None) => p,
        _ => Placement::Host,
    }
}

pub fn resolve_placement(
    req: &PlacementRequest,
    devices: &[DeviceInfo],
) -> Result<Placement, String> {
    match req {
        // Without the inputs at hand: the host, where any input can reach.
        PlacementRequest::Host | PlacementRequest::WithInputs => Ok(Placement::Host),
        PlacementRequest::Device(sel) => select_devices(sel, devices)
            .first()
            .map(|d| Placement::Device(d.id))
            .ok_or_else(|| format!("no device matches {sel:?}")),
    }
}

/// Devices matching a selector, in list order.
pub fn select_devices<'a>(sel: &DeviceSelector, devices: &'a [DeviceInfo]) -> Vec<&'a DeviceInfo> {
    devices
        .iter()
        .filter(|d| match sel {
            DeviceSelector::Index(i) => d.id.0 == *i,
            DeviceSelector::Kind(k) => d.kind == *k,
            DeviceSelector::Name(n) => {
                d.name.to_lowercase().contains(&n.to_lowercase()) || d.label() == *n
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GPU: Placement = Placement::Device(DeviceId(0));
    const CPU: Placement = Placement::Device(DeviceId(1));

    #[test]
    fn with_inputs_runs_where_most_inputs_are() {
        assert_eq!(with_inputs([GPU, GPU, CPU].into_iter()), GPU);
        assert_eq!(
            with_inputs([GPU, CPU].into_iter()),
            Placement::Host,
            "a tie"
        );
        let host = Placement::Host;
        assert_eq!(with_inputs([host, host, GPU].into_iter()), host);
        assert_eq!(with_inputs(std::iter::empty()), host);
    }

    #[test]
    fn a_part_runs_on_its_device_whatever_the_node_asks() {
        let at = place_instance(
            "x",
            PlacementRequest::Host,
            Some(DeviceId(1)),
            std::iter::empty(),
            &[],
        );
        assert_eq!(at.unwrap(), CPU);
        let none = place_instance(
            "x",
            PlacementRequest::Device(DeviceSelector::Index(3)),
            None,
            std::iter::empty(),
            &[],
        );
        assert_eq!(
            none.unwrap_err().to_string(),
            "planning x: no device matches Index(3)"
        );
    }
}
