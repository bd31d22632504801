//! The plan as `drr validate` and `drr render --plan` print it: parts, pruned nodes, one line
//! per instance (where it runs and what it reads), streaming, memory per device, the output.

use std::fmt;

use super::Plan;
use crate::device::Placement;
use crate::node::Vocabulary;

impl<V: Vocabulary> fmt::Display for Plan<V> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let count = |n: usize, what: &str| match n {
            1 => format!("1 {what}"),
            n => format!("{n} {what}s"),
        };
        writeln!(
            f,
            "plan: {}, {}, {}",
            count(self.parts.len(), "part"),
            count(self.instances.len(), "instance"),
            count(self.resources.len(), "resource")
        )?;
        for (i, p) in self.parts.iter().enumerate() {
            let dev = self.device(p.device).map_or("?".into(), |d| d.label());
            writeln!(f, "  part {i} on {dev}: {}", p.summary)?;
        }
        if !self.pruned.is_empty() {
            writeln!(f, "  pruned (nothing to do): {}", self.pruned.join(", "))?;
        }
        for inst in &self.instances {
            let at = match inst.placement {
                Placement::Host => "host".to_string(),
                Placement::Device(d) => {
                    let dev = self.device(d).map_or("?".into(), |d| d.label());
                    match inst.compute_lane {
                        0 => dev,
                        k => format!("{dev} q{k}"),
                    }
                }
            };
            let ins: Vec<String> = inst
                .inputs
                .iter()
                .flatten()
                .map(|r| self.resources[r.0].label.clone())
                .collect();
            let note = inst
                .note
                .as_ref()
                .map_or(String::new(), |n| format!("  ({n})"));
            writeln!(
                f,
                "  {:<28} on {:<6} <- [{}]{note}",
                inst.label,
                at,
                ins.join(", ")
            )?;
        }
        if let Some(s) = self.stream_slots {
            writeln!(f, "  streamed: {s} slot(s) per device, setup every frame")?;
        }
        if let Some(why) = &self.fallback {
            writeln!(f, "  fallback: {why}")?;
        }
        if let Some(n) = self.compute_queues {
            writeln!(f, "  compute queues: {n} per device (placement)")?;
        }
        let resident = self.resident_by_device();
        for ((d, bytes), (_, kept)) in self.memory_by_device().into_iter().zip(resident) {
            let label = self.device(d).map_or("?".into(), |d| d.label());
            let mib = |b: u64| b as f64 / (1 << 20) as f64;
            writeln!(
                f,
                "  memory on {label}: {:.1} MiB during setup, {:.1} MiB resident",
                mib(bytes),
                mib(kept)
            )?;
        }
        write!(f, "  output: {}", self.resources[self.output.0].label)
    }
}
