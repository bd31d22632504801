//! `drr devices`: every OpenCL platform and device, and a calibration render on each.

use drr::DrrError;

fn fmt_bytes(b: u64) -> String {
    if b >= 1 << 30 {
        format!("{:.1} GiB", b as f64 / (1u64 << 30) as f64)
    } else {
        format!("{:.0} MiB", b as f64 / (1u64 << 20) as f64)
    }
}

pub fn devices() -> Result<(), DrrError> {
    let list = drr::engine::backend::opencl::probe().map_err(DrrError::Devices)?;
    println!(
        "{:<4} {:<6} {:<34} {:<28} {:>4} {:>6} {:>10} {:>10}  3D image max",
        "idx", "type", "device", "platform", "CUs", "MHz", "memory", "max alloc"
    );
    for d in &list {
        let img = if d.image_support {
            format!(
                "{}x{}x{}",
                d.image3d_max[0], d.image3d_max[1], d.image3d_max[2]
            )
        } else {
            "none".into()
        };
        println!(
            "{:<4} {:<6} {:<34} {:<28} {:>4} {:>6} {:>10} {:>10}  {}",
            d.id.0,
            d.kind.to_string(),
            truncate(&d.name, 34),
            truncate(&d.platform, 28),
            d.compute_units,
            d.clock_mhz,
            fmt_bytes(d.global_mem_bytes),
            fmt_bytes(d.max_alloc_bytes),
            img
        );
    }
    // Ranks: a short calibration render on each device alone.
    if let Ok(exec) = drr::open_opencl(&|_| true) {
        println!(
            "\nranks (calibration: 64x64 rays through a 64x64x40 phantom; nominal = compute units x clock x lanes):"
        );
        for r in drr::render::calibrate(&exec, exec.devices()) {
            let measured = r.rays_per_s.map_or_else(
                || format!("failed: {}", r.note.clone().unwrap_or_default()),
                |v| format!("{v:.3e} rays/s"),
            );
            println!(
                "  {:<6} {:<34} {measured:<24} nominal {:.3e}",
                r.device.label(),
                truncate(&r.device.name, 34),
                r.nominal
            );
        }
    }
    Ok(())
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).collect::<String>() + "…"
    }
}
