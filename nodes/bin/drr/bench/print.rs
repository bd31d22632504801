//! The throughput table as it is printed: the header and one line per row.

use super::options::BenchOptions;
use super::report::ThroughputRow;

/// The section's title and the table's column names.
pub fn throughput_header(opts: &BenchOptions, out: &mut dyn FnMut(&str)) {
    out(&format!(
        "\n1. Throughput: body phantom (HU), {:?} march step {} voxel(s), {:?} bricks{}{}, composite {:?}, {}x{} detector, {} views over 360 deg",
        opts.model,
        opts.step_voxels,
        opts.storage,
        if opts.layout.bricks_per_device > 1 {
            format!(", {} per device", opts.layout.bricks_per_device)
        } else {
            String::new()
        },
        if opts.layout.downsample > 1 {
            format!(", downsampled {}x", opts.layout.downsample)
        } else {
            String::new()
        },
        opts.layout.composite,
        opts.detector[0],
        opts.detector[1],
        opts.angles
    ));
    out(&format!(
        "{:<16} {:<18} {:<15} {:>5} {:>9} {:>9} {:>9} {:>11} {:>9} {:>8}  {}",
        "volume",
        "devices",
        "policy",
        "views",
        "fps med",
        "min",
        "max",
        "2 in flight",
        "(med)",
        "upload s",
        "memory per device; time per node"
    ));
}

/// `512x512x512`.
pub fn size_name(size: [usize; 3]) -> String {
    format!("{}x{}x{}", size[0], size[1], size[2])
}

/// One row of the table.
pub fn print_row(row: &ThroughputRow, out: &mut dyn FnMut(&str)) {
    let shares = row
        .device_share
        .iter()
        .map(|(d, f)| format!("{d} {:.0}%", 100.0 * f))
        .collect::<Vec<_>>()
        .join(" ");
    let mem = row
        .memory_bytes
        .iter()
        .map(|(d, b)| format!("{d} {} MiB", b >> 20))
        .collect::<Vec<_>>()
        .join(", ");
    let nodes = row
        .nodes
        .iter()
        .filter(|n| n.share >= 0.01)
        .map(|n| format!("{} {} {:.0}%", n.device, n.node, 100.0 * n.share))
        .collect::<Vec<_>>()
        .join(", ");
    let mpi = row.mpi.as_ref().map_or(String::new(), |m| {
        format!(
            "; compositing ({}) {:.3} ms/frame median ({:.3}..{:.3}; rank 0: exchange {:.3}, add {:.3}, collect {:.3} ms, {:.1} KiB in)",
            m.scheme,
            m.composite_ms.median,
            m.composite_ms.min,
            m.composite_ms.max,
            m.exchange_ms,
            m.sum_ms,
            m.collect_ms,
            m.kib_in
        )
    });
    out(&format!(
        "{:<16} {:<18} {:<15} {:>5} {:>9.1} {:>9.1} {:>9.1} {:>11} {:>9} {:>8.2}  {mem}; render time {shares}; {nodes}; {:.2} G samples/s{mpi}{}",
        size_name(row.size),
        row.devices,
        row.policy,
        row.views,
        row.fps.median,
        row.fps.min,
        row.fps.max,
        row.overlapped_fps
            .map_or("-".to_string(), |f| format!("{f:.1}")),
        row.overlapped_view_fps
            .map_or("-".to_string(), |f| format!("{:.1}", f.median)),
        row.upload_s,
        row.gsamples_per_s,
        if row.note.is_empty() {
            String::new()
        } else {
            format!(" ({})", row.note)
        }
    ));
}
