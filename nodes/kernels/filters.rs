//! CPU mirrors of kernels/filters.cl.

use drr_engine::CpuLaunch;

use super::define_int;

/// In place over the first `n` values of argument 0, for kernels `(v, n, ...)`.
fn map(l: &mut CpuLaunch<'_>, f: impl Fn(f32) -> f32) -> Result<(), String> {
    let n = l.u32(1)? as usize;
    let v = l.take_f32(0)?;
    if v.len() < n {
        return Err(format!("buffer of {} values for n = {n}", v.len()));
    }
    v[..n].iter_mut().for_each(|x| *x = f(*x));
    Ok(())
}

pub(crate) fn hu_to_mu_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let mu = l.f32(2)?;
    map(l, |v| 0f32.max(mu * (1.0 + v / 1000.0)))
}
pub(crate) fn gain_offset_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (g, o) = (l.f32(2)?, l.f32(3)?);
    map(l, |v| v * g + o)
}
pub(crate) fn threshold_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let below = l.f32(2)?;
    map(l, |v| if v < below { 0.0 } else { v })
}
pub(crate) fn clamp_range_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (low, high) = (l.f32(2)?, l.f32(3)?);
    map(l, |v| v.max(low).min(high))
}
pub(crate) fn beer_lambert_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    map(l, |v| (-v).exp())
}
pub(crate) fn invert_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    map(l, |v| 1.0 - v)
}
pub(crate) fn window16_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (mut low, mut high) = (l.f32(2)?, l.f32(3)?);
    let limits = l.take_f32(4)?;
    if define_int(l, "AUTO_WINDOW", 0)? != 0 {
        (low, high) = (limits[0], limits[1]);
    }
    let span = high - low;
    map(l, move |v| {
        let x = if span > 0.0 { (v - low) / span } else { 0.0 };
        (x.clamp(0.0, 1.0) * 65535.0).round_ties_even()
    })
}
pub(crate) fn unit_window_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (mut low, mut span) = (l.f32(2)?, l.f32(3)?);
    let limits = l.take_f32(4)?;
    if define_int(l, "AUTO_WINDOW", 0)? != 0 {
        (low, span) = (limits[0], limits[1] - limits[0]);
    }
    map(l, move |v| {
        let x = if span > 0.0 { (v - low) / span } else { 0.0 };
        x.clamp(0.0, 1.0)
    })
}
pub(crate) fn gamma_curve_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let gamma = l.f32(2)?;
    map(l, |v| v.clamp(0.0, 1.0).powf(gamma))
}
pub(crate) fn min_max_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let n = l.u32(1)? as usize;
    let src = l.take_f32(0)?;
    let limits = l.take_f32(2)?;
    let (mut a, mut b) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in &src[..n.min(src.len())] {
        a = a.min(v);
        b = b.max(v);
    }
    limits[0] = a;
    limits[1] = b;
    Ok(())
}
