//! CPU mirrors of kernels/physics.cl: the same f32 steps in the same order (the noise in f64,
//! through the library's own sampler), so the host queue, the simulated backend and an OpenCL
//! device compute the same image.

use drr_engine::{CpuLaunch, KernelDef, ProgramSource};

use super::define_int;
use crate::physics::labels::coded_density;
use crate::physics::materials::density_at;
use crate::physics::noise::noisy_pixel;

pub static PHYSICS_CL: ProgramSource = ProgramSource {
    file: "physics.cl",
    text: include_str!("../../kernels/physics.cl"),
};

pub static MATERIAL_DENSITY: KernelDef = KernelDef {
    program: &PHYSICS_CL,
    entry: "material_density",
    cpu: material_density_cpu,
};
pub static CODED_DENSITY: KernelDef = KernelDef {
    program: &PHYSICS_CL,
    entry: "coded_density",
    cpu: coded_density_cpu,
};
pub static POLYCHROMATIC: KernelDef = KernelDef {
    program: &PHYSICS_CL,
    entry: "polychromatic",
    cpu: polychromatic_cpu,
};
pub static SCATTER_SOURCE: KernelDef = KernelDef {
    program: &PHYSICS_CL,
    entry: "scatter_source",
    cpu: scatter_source_cpu,
};
pub static SCATTER_ADD: KernelDef = KernelDef {
    program: &PHYSICS_CL,
    entry: "scatter_add",
    cpu: scatter_add_cpu,
};
pub static LINE_INTEGRAL_OF: KernelDef = KernelDef {
    program: &PHYSICS_CL,
    entry: "line_integral_of",
    cpu: line_integral_of_cpu,
};
/// Needs doubles (cl_khr_fp64).
pub static NOISE: KernelDef = KernelDef {
    program: &PHYSICS_CL,
    entry: "noise",
    cpu: noise_cpu,
};

fn n_of(l: &CpuLaunch<'_>, len: usize) -> Result<usize, String> {
    let n = l.u32(1)? as usize;
    if n > len {
        return Err(format!("buffer of {len} values for n = {n}"));
    }
    Ok(n)
}

/// The density points of a launch: (HU, g/cm³, slope, 0) per point, as `density_at` takes them.
pub(crate) fn points_of(np: i32, ph: [f32; 4], pr: [f32; 4], ps: [f32; 4]) -> Vec<[f32; 4]> {
    (0..np.clamp(2, 4) as usize)
        .map(|k| [ph[k], pr[k], ps[k], 0.0])
        .collect()
}

pub(crate) fn coded_density_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let m = l.i32(2)?;
    let v = l.take_f32(0)?;
    let n = n_of(l, v.len())?;
    for x in &mut v[..n] {
        *x = coded_density(*x, m);
    }
    Ok(())
}

pub(crate) fn material_density_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let shape = l.i32x4(2)?;
    let upper = l.f32x4(3)?;
    let points = points_of(shape[2], l.f32x4(4)?, l.f32x4(5)?, l.f32x4(6)?);
    let bounds = &upper[..shape[1].clamp(0, 4) as usize];
    let v = l.take_f32(0)?;
    let n = n_of(l, v.len())?;
    for x in &mut v[..n] {
        let hu = *x;
        let m = bounds.iter().filter(|&&t| t < hu).count() as i32;
        *x = if m == shape[0] {
            density_at(&points, hu)
        } else {
            0.0
        };
    }
    Ok(())
}

pub(crate) fn polychromatic_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let channels = define_int(l, "CHANNELS", 1)?.clamp(1, 4) as usize;
    let intensity = define_int(l, "OUTPUT_INTENSITY", 0)? != 0;
    let n = l.u32(5)? as usize;
    let bins = l.u32(6)? as usize;
    let total = l.f32(9)?;
    let out = l.take_f32(0)?;
    let mut lines: Vec<&[f32]> = Vec::new();
    if define_int(l, "PACKED", 0)? != 0 {
        // One input of `channels` planes, n floats apart.
        let all: &[f32] = l.take_f32(1)?;
        for m in 0..channels {
            lines.push(all.get(m * n..).unwrap_or(&[]));
        }
    } else {
        for m in 0..channels {
            lines.push(l.take_f32(1 + m)?);
        }
    }
    let w = l.take_f32(7)?;
    let c = l.take_f32(8)?;
    if n > out.len() || lines.iter().any(|x| x.len() < n) || w.len() < bins || c.len() < 4 * bins {
        return Err(format!("buffers too small for {n} pixels and {bins} bins"));
    }
    for (i, o) in out[..n].iter_mut().enumerate() {
        let mut v = [0f32; 4];
        for (m, x) in lines.iter().enumerate() {
            v[m] = x[i];
        }
        let att = |k: &[f32]| k[0] * v[0] + k[1] * v[1] + k[2] * v[2] + k[3] * v[3];
        let bins_c = c[..4 * bins].chunks_exact(4);
        let mut a_min = f32::INFINITY;
        for k in bins_c.clone() {
            a_min = a_min.min(att(k));
        }
        let mut s = 0f32;
        for (wb, k) in w[..bins].iter().zip(bins_c) {
            s += wb * (a_min - att(k)).exp();
        }
        let li = a_min - (s / total).ln();
        *o = if intensity { (-li).exp() } else { li };
    }
    Ok(())
}

pub(crate) fn scatter_source_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let n = l.u32(3)? as usize;
    let single = l.i32(4)? != 0;
    let p = l.take_f32(0)?;
    let q = l.take_f32(1)?;
    let ones = l.take_f32(2)?;
    if n > p.len().min(q.len()).min(ones.len()) {
        return Err(format!("buffers too small for {n} pixels"));
    }
    for i in 0..n {
        let x = p[i].max(0.0);
        q[i] = match (single, x > 0.0) {
            (true, true) => x * (-x.ln()).max(0.0),
            (true, false) => 0.0,
            (false, _) => x,
        };
        ones[i] = 1.0;
    }
    Ok(())
}

pub(crate) fn scatter_add_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let spr = l.f32(4)?;
    let p = l.take_f32(0)?;
    let n = n_of(l, p.len())?;
    let q = l.take_f32(2)?;
    let norm = l.take_f32(3)?;
    if n > q.len().min(norm.len()) {
        return Err(format!("buffers too small for {n} pixels"));
    }
    for i in 0..n {
        let d = norm[i];
        let s = if d > 0.0 { (q[i] / d).max(0.0) } else { 0.0 };
        p[i] += spr * s;
    }
    Ok(())
}

pub(crate) fn line_integral_of_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let floor = l.f32(2)?;
    let v = l.take_f32(0)?;
    let n = n_of(l, v.len())?;
    v[..n].iter_mut().for_each(|x| *x = -(x.max(floor)).ln());
    Ok(())
}

/// A double from the (low, high) words of its bit pattern, as the kernel rebuilds it.
pub(crate) fn f64_of(lo: i32, hi: i32) -> f64 {
    f64::from_bits(((hi as u32 as u64) << 32) | lo as u32 as u64)
}

/// The (low, high) words of a double's or a u64's bits, for an int4 argument.
pub(crate) fn words(bits: u64) -> [i32; 2] {
    [bits as u32 as i32, (bits >> 32) as u32 as i32]
}

pub(crate) fn noise_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let seed = l.i32x4(2)?;
    let ph = l.i32x4(3)?;
    let seed = ((seed[1] as u32 as u64) << 32) | seed[0] as u32 as u64;
    let (n0, sigma) = (f64_of(ph[0], ph[1]), f64_of(ph[2], ph[3]));
    let v = l.take_f32(0)?;
    let n = n_of(l, v.len())?;
    for (i, x) in v[..n].iter_mut().enumerate() {
        *x = noisy_pixel(*x, i as u32, seed, n0, sigma);
    }
    Ok(())
}
