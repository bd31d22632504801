//! Where frame time goes: command durations summed per node and device, busy time per device,
//! and the critical path through the dependencies; and, with [`Profile::with_setup`], where
//! the setup's time went.

use std::collections::HashMap;
use std::fmt;

use serde::Serialize;

use super::Phase;
use super::clock::{clock_offsets, host_span};
use super::events::{FrameRecords, node_name};
use crate::device::{Placement, Queue};
use crate::exec::CommandRecord;
use crate::node::Vocabulary;
use crate::plan::Plan;

/// One node on one device.
#[derive(Clone, Debug, Serialize)]
pub struct ProfileRow {
    /// `host` or the device label (`gpu0`).
    pub device: String,
    pub placement: Placement,
    pub node: String,
    /// Commands over all frames.
    pub commands: usize,
    /// Summed command durations over all frames.
    pub time_ns: u64,
    /// Fraction of the device's summed command time; a device's shares sum to 1.
    pub share: f64,
}

/// One device (or the host).
#[derive(Clone, Debug, Serialize)]
pub struct DeviceProfile {
    pub device: String,
    pub placement: Placement,
    /// Summed command durations over all frames (overlapping queues count twice).
    pub work_ns: u64,
    /// Time at least one of its queues was busy, over all frames.
    pub busy_ns: u64,
    /// `busy_ns` over the frames' summed wall time.
    pub busy_fraction: f64,
}

/// Where frame time goes, per node and device (cf. the paper's Fig. 5 breakdown).
#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    pub frames: usize,
    /// Summed host wall time of the frames.
    pub wall_ns: u64,
    /// By device (host first, then plan order), then by first appearance.
    pub rows: Vec<ProfileRow>,
    pub devices: Vec<DeviceProfile>,
    /// Mean over frames of the longest chain of command durations through the dependencies
    /// (waits, and in-order queues): no schedule on these queues makes a frame shorter.
    pub critical_path_ns: f64,
    /// The instance labels along the longest frame's critical path.
    pub critical_path: Vec<String>,
    /// The session's setup, when given (see [`Profile::with_setup`]).
    pub setup: Option<SetupProfile>,
}

/// Where the setup's time went (uploads, pre-filters), per node and device.
#[derive(Clone, Debug, Serialize)]
pub struct SetupProfile {
    /// Host wall time of the setup, allocations included.
    pub wall_ns: u64,
    pub commands: usize,
    /// As [`Profile::rows`], over the setup's commands.
    pub rows: Vec<ProfileRow>,
}

fn device_label<V: Vocabulary>(plan: &Plan<V>, p: Placement) -> String {
    match p {
        Placement::Host => "host".into(),
        Placement::Device(d) => plan
            .device(d)
            .map_or_else(|| format!("device{}", d.0), |i| i.label()),
    }
}

/// Critical path of one frame: (length, steps along it).
fn critical_path(records: &[CommandRecord], durations: &[u64]) -> (u64, Vec<usize>) {
    let index: HashMap<usize, usize> = records
        .iter()
        .enumerate()
        .map(|(i, r)| (r.step, i))
        .collect();
    let mut best = vec![0u64; records.len()];
    let mut via: Vec<Option<usize>> = vec![None; records.len()];
    let mut last_on_queue: HashMap<Queue, usize> = HashMap::new();
    // Steps are in schedule order: waits and earlier commands of a queue come first.
    for (i, r) in records.iter().enumerate() {
        let preds = r
            .waits
            .iter()
            .filter_map(|w| index.get(&w.step()).copied())
            .chain(last_on_queue.get(&r.queue).copied())
            .filter(|&j| j < i);
        let (before, from) = preds.map(|j| (best[j], Some(j))).max().unwrap_or((0, None));
        best[i] = before + durations[i];
        via[i] = from;
        last_on_queue.insert(r.queue, i);
    }
    let Some((mut at, &length)) = best.iter().enumerate().max_by_key(|(_, b)| **b) else {
        return (0, Vec::new());
    };
    let mut path = vec![at];
    while let Some(j) = via[at] {
        path.push(j);
        at = j;
    }
    path.reverse();
    (length, path)
}

/// Total length of the union of intervals.
fn union_ns(mut spans: Vec<(u64, u64)>) -> u64 {
    spans.sort_unstable();
    let mut total = 0;
    let mut current: Option<(u64, u64)> = None;
    for (s, e) in spans {
        match current {
            Some((cs, ce)) if s <= ce => current = Some((cs, ce.max(e))),
            Some((cs, ce)) => {
                total += ce - cs;
                current = Some((s, e));
            }
            None => current = Some((s, e)),
        }
    }
    total + current.map_or(0, |(s, e)| e - s)
}

/// Per-node shares of each device's time over `frames`, busy time per device and the critical
/// path. Nodes are grouped by [`node_name`], so the parts of a per-part node on one device
/// form one row. A command's duration is device `end - start` where the backend gave
/// timestamps, else its host span.
pub fn profile<V: Vocabulary>(plan: &Plan<V>, frames: &[FrameRecords<'_>]) -> Profile {
    let mut rows: Vec<ProfileRow> = Vec::new();
    let mut spans: HashMap<Placement, Vec<(u64, u64)>> = HashMap::new();
    let mut paths_ns = 0u64;
    let mut longest: (u64, Vec<String>) = (0, Vec::new());
    let mut walls = Vec::with_capacity(frames.len());
    for (k, f) in frames.iter().enumerate() {
        walls.push((f.started_ns, f.started_ns + f.wall_ns));
        let durations = add_rows(
            plan,
            &mut rows,
            &mut spans,
            Phase::Frame,
            k as u64,
            f.records,
        );
        let (length, path) = critical_path(f.records, &durations);
        paths_ns += length;
        if length >= longest.0 {
            let mut labels: Vec<String> = path
                .into_iter()
                .map(|i| f.records[i].label.clone())
                .collect();
            // An instance's consecutive commands (a filter's ops) read as one step.
            labels.dedup();
            longest = (length, labels);
        }
    }
    let wall_ns = union_ns(walls);
    let devices = share_rows(&mut rows)
        .into_iter()
        .map(|(p, work_ns)| {
            let busy_ns = union_ns(spans.remove(&p).unwrap_or_default());
            DeviceProfile {
                device: device_label(plan, p),
                placement: p,
                work_ns,
                busy_ns,
                busy_fraction: if wall_ns > 0 {
                    busy_ns as f64 / wall_ns as f64
                } else {
                    0.0
                },
            }
        })
        .collect();
    Profile {
        frames: frames.len(),
        wall_ns,
        rows,
        devices,
        critical_path_ns: if frames.is_empty() {
            0.0
        } else {
            paths_ns as f64 / frames.len() as f64
        },
        critical_path: longest.1,
        setup: None,
    }
}

impl Profile {
    /// The profile with the session's setup (see [`FrameRecords::setup_of`]).
    pub fn with_setup<V: Vocabulary>(mut self, plan: &Plan<V>, setup: FrameRecords<'_>) -> Profile {
        let mut rows = Vec::new();
        add_rows(
            plan,
            &mut rows,
            &mut HashMap::new(),
            Phase::Setup,
            0,
            setup.records,
        );
        share_rows(&mut rows);
        self.setup = Some(SetupProfile {
            wall_ns: setup.wall_ns,
            commands: setup.records.len(),
            rows,
        });
        self
    }
}

/// Adds each of one frame's (or setup's) records to its node's row on its device and its span
/// to `spans`; returns the records' durations.
fn add_rows<V: Vocabulary>(
    plan: &Plan<V>,
    rows: &mut Vec<ProfileRow>,
    spans: &mut HashMap<Placement, Vec<(u64, u64)>>,
    phase: Phase,
    frame: u64,
    records: &[CommandRecord],
) -> Vec<u64> {
    let offsets = clock_offsets(phase, frame, records);
    let mut durations = Vec::with_capacity(records.len());
    for r in records {
        let (s, e) = host_span(r, &offsets);
        let placement = r.queue.placement();
        spans.entry(placement).or_default().push((s, e));
        durations.push(e - s);
        let node = node_name(&r.label);
        match rows
            .iter_mut()
            .find(|row| row.placement == placement && row.node == node)
        {
            Some(row) => {
                row.commands += 1;
                row.time_ns += e - s;
            }
            None => rows.push(ProfileRow {
                device: device_label(plan, placement),
                placement,
                node,
                commands: 1,
                time_ns: e - s,
                share: 0.0,
            }),
        }
    }
    durations
}

/// Orders the rows host first, then devices in id order (within a device, first appearance),
/// and sets each row's share of its device's time; returns each placement's summed time.
fn share_rows(rows: &mut [ProfileRow]) -> Vec<(Placement, u64)> {
    rows.sort_by_key(|r| r.placement);
    let mut placements: Vec<Placement> = rows.iter().map(|r| r.placement).collect();
    placements.dedup();
    placements
        .into_iter()
        .map(|p| {
            let mine: Vec<&mut ProfileRow> = rows.iter_mut().filter(|r| r.placement == p).collect();
            let work_ns: u64 = mine.iter().map(|r| r.time_ns).sum();
            let n = mine.len();
            for r in mine {
                r.share = if work_ns > 0 {
                    r.time_ns as f64 / work_ns as f64
                } else {
                    1.0 / n as f64
                };
            }
            (p, work_ns)
        })
        .collect()
}

impl fmt::Display for Profile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.frames.max(1) as f64;
        let ms = |ns: u64| ns as f64 / n / 1e6;
        writeln!(
            f,
            "profile over {} frame(s): {:.3} ms per frame, critical path {:.3} ms",
            self.frames,
            ms(self.wall_ns),
            self.critical_path_ns / 1e6
        )?;
        writeln!(
            f,
            "  {:<8} {:<36} {:>8} {:>12} {:>7}",
            "device", "node", "commands", "ms/frame", "share"
        )?;
        for r in &self.rows {
            writeln!(
                f,
                "  {:<8} {:<36} {:>8} {:>12.3} {:>6.1}%",
                r.device,
                r.node,
                r.commands,
                ms(r.time_ns),
                r.share * 100.0
            )?;
        }
        writeln!(
            f,
            "  {:<8} {:>12} {:>12} {:>9}",
            "device", "busy ms", "work ms", "of frame"
        )?;
        for d in &self.devices {
            writeln!(
                f,
                "  {:<8} {:>12.3} {:>12.3} {:>8.1}%",
                d.device,
                ms(d.busy_ns),
                ms(d.work_ns),
                d.busy_fraction * 100.0
            )?;
        }
        write!(f, "  critical path: {}", self.critical_path.join(" -> "))?;
        if let Some(s) = &self.setup {
            let ms = |ns: u64| ns as f64 / 1e6;
            write!(
                f,
                "\nsetup: {:.3} ms, {} command(s)\n  {:<8} {:<36} {:>8} {:>12} {:>7}",
                ms(s.wall_ns),
                s.commands,
                "device",
                "node",
                "commands",
                "ms",
                "share"
            )?;
            for r in &s.rows {
                write!(
                    f,
                    "\n  {:<8} {:<36} {:>8} {:>12.3} {:>6.1}%",
                    r.device,
                    r.node,
                    r.commands,
                    ms(r.time_ns),
                    r.share * 100.0
                )?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::clock::test_record as rec;
    use super::*;
    use crate::device::{DeviceId, Lane};
    use crate::schedule::Wait;

    #[test]
    fn unions_merge_overlaps() {
        assert_eq!(union_ns(vec![(0, 10), (5, 15), (20, 25)]), 20);
        assert_eq!(union_ns(vec![]), 0);
        assert_eq!(union_ns(vec![(3, 3)]), 0);
    }

    #[test]
    fn critical_path_follows_waits_and_queues() {
        let c = Queue::Device(DeviceId(0), Lane::Compute(0));
        let t = Queue::Device(DeviceId(0), Lane::Transfer);
        let mut r = vec![
            rec(0, c, (0, 0), Some((10, 20))),
            rec(1, t, (0, 0), Some((10, 15))),
            rec(2, c, (0, 0), Some((20, 50))),
            rec(3, Queue::Host, (60, 70), None),
        ];
        r[3].waits = vec![Wait::Host(1), Wait::Host(2)];
        let d: Vec<u64> = vec![10, 5, 30, 10];
        let (len, path) = critical_path(&r, &d);
        assert_eq!(len, 50);
        assert_eq!(path, vec![0, 2, 3]);
    }
}
