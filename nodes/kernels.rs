//! The OpenCL kernels (kernels/*.cl, embedded and labelled by file name) and their CPU
//! references. A reference mirrors its kernel operation for operation in f32, so the host queue,
//! the simulated backend and an OpenCL device compute the same image.

use drr_engine::{CpuLaunch, KernelDef, ProgramSource};

pub static MARCH_CL: ProgramSource = ProgramSource {
    file: "march.cl",
    text: include_str!("../kernels/march.cl"),
};
pub static FILTERS_CL: ProgramSource = ProgramSource {
    file: "filters.cl",
    text: include_str!("../kernels/filters.cl"),
};
pub static COMPOSITE_CL: ProgramSource = ProgramSource {
    file: "composite.cl",
    text: include_str!("../kernels/composite.cl"),
};

pub static MARCH: KernelDef = KernelDef {
    program: &MARCH_CL,
    entry: "march",
    cpu: march_cpu,
};
pub static HU_TO_MU: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "hu_to_mu",
    cpu: hu_to_mu_cpu,
};
pub static GAIN_OFFSET: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "gain_offset",
    cpu: gain_offset_cpu,
};
pub static BEER_LAMBERT: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "beer_lambert",
    cpu: beer_lambert_cpu,
};
pub static INVERT: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "invert",
    cpu: invert_cpu,
};
pub static WINDOW16: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "window16",
    cpu: window16_cpu,
};
pub static MIN_MAX: KernelDef = KernelDef {
    program: &FILTERS_CL,
    entry: "min_max",
    cpu: min_max_cpu,
};
pub static ZERO: KernelDef = KernelDef {
    program: &COMPOSITE_CL,
    entry: "zero",
    cpu: zero_cpu,
};
pub static ACCUMULATE: KernelDef = KernelDef {
    program: &COMPOSITE_CL,
    entry: "accumulate",
    cpu: accumulate_cpu,
};

/// Every kernel, for build checks.
pub static ALL: &[&KernelDef] = &[
    &MARCH,
    &HU_TO_MU,
    &GAIN_OFFSET,
    &BEER_LAMBERT,
    &INVERT,
    &WINDOW16,
    &MIN_MAX,
    &ZERO,
    &ACCUMULATE,
];

fn define_int(l: &CpuLaunch<'_>, name: &str, default: i64) -> Result<i64, String> {
    match l.define(name) {
        None => Ok(default),
        Some(v) => v
            .parse()
            .map_err(|_| format!("define {name}={v} is not an integer")),
    }
}

/// Arguments of one ray march, as the kernel receives them (global index coordinates).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarchArgs {
    pub origin: [i32; 4],
    pub dims: [i32; 4],
    pub lo: [f32; 4],
    pub hi: [f32; 4],
    pub d00: [f32; 4],
    pub a00: [f32; 4],
    pub dcol: [f32; 4],
    pub drow: [f32; 4],
    pub mx: [f32; 4],
    pub my: [f32; 4],
    pub mz: [f32; 4],
    pub rect: [i32; 4],
    pub step_mm: f32,
    pub centre: [f32; 4],
    pub trange: [f32; 4],
    pub core_lo: [i32; 4],
    pub core_hi: [i32; 4],
}

/// The `MODEL` define of march.cl.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MarchModel {
    Nearest = 0,
    Trilinear = 1,
    Exact = 2,
}

fn voxel(vol: &[f32], dims: [i32; 4], x: i32, y: i32, z: i32) -> f32 {
    if x < 0 || y < 0 || z < 0 || x >= dims[0] || y >= dims[1] || z >= dims[2] {
        return 0.0;
    }
    vol[(z as usize * dims[1] as usize + y as usize) * dims[0] as usize + x as usize]
}

fn sample(vol: &[f32], a: &MarchArgs, trilinear: bool, px: f32, py: f32, pz: f32) -> f32 {
    let (o, d) = (a.origin, a.dims);
    if !trilinear {
        let x = (px + 0.5).floor() as i32 - o[0];
        let y = (py + 0.5).floor() as i32 - o[1];
        let z = (pz + 0.5).floor() as i32 - o[2];
        return voxel(vol, d, x, y, z);
    }
    let (fx, fy, fz) = (px.floor(), py.floor(), pz.floor());
    let (wx, wy, wz) = (px - fx, py - fy, pz - fz);
    let (x, y, z) = (fx as i32 - o[0], fy as i32 - o[1], fz as i32 - o[2]);
    let c000 = voxel(vol, d, x, y, z);
    let c100 = voxel(vol, d, x + 1, y, z);
    let c010 = voxel(vol, d, x, y + 1, z);
    let c110 = voxel(vol, d, x + 1, y + 1, z);
    let c001 = voxel(vol, d, x, y, z + 1);
    let c101 = voxel(vol, d, x + 1, y, z + 1);
    let c011 = voxel(vol, d, x, y + 1, z + 1);
    let c111 = voxel(vol, d, x + 1, y + 1, z + 1);
    let c00 = c000 + wx * (c100 - c000);
    let c10 = c010 + wx * (c110 - c010);
    let c01 = c001 + wx * (c101 - c001);
    let c11 = c011 + wx * (c111 - c011);
    let c0 = c00 + wy * (c10 - c00);
    let c1 = c01 + wy * (c11 - c01);
    c0 + wz * (c1 - c0)
}

fn slab(o: f32, d: f32, lo: f32, hi: f32, t0: &mut f32, t1: &mut f32) {
    if d == 0.0 {
        if !(o >= lo && o < hi) {
            *t0 = f32::INFINITY;
            *t1 = f32::NEG_INFINITY;
        }
        return;
    }
    let (a, b) = ((lo - o) / d, (hi - o) / d);
    *t0 = t0.max(a.min(b));
    *t1 = t1.min(a.max(b));
}

fn kahan_add(sum: f32, v: f32, comp: &mut f32) -> f32 {
    let y = v - *comp;
    let s = sum + y;
    *comp = (s - sum) - y;
    s
}

fn first_cell(x: f32, centre: f32, lo: i32, hi: i32) -> i32 {
    ((x + centre + 0.5).floor() as i32).clamp(lo, hi - 1)
}

fn next_boundary(o: f32, d: f32, i: i32, centre: f32) -> f32 {
    if d == 0.0 {
        return f32::INFINITY;
    }
    let b = (i as f32 - centre) + if d > 0.0 { 0.5 } else { -0.5 };
    (b - o) / d
}

/// One pixel of the march kernel: the line integral of this brick along the pixel's ray.
pub fn march_pixel(vol: &[f32], a: &MarchArgs, model: MarchModel, r: i32, c: i32) -> f32 {
    let (cc, rr) = ((a.rect[1] + c) as f32, (a.rect[0] + r) as f32);
    let ox = a.a00[0] + cc * a.dcol[0] + rr * a.drow[0];
    let oy = a.a00[1] + cc * a.dcol[1] + rr * a.drow[1];
    let oz = a.a00[2] + cc * a.dcol[2] + rr * a.drow[2];
    let d = a.d00;
    let (dx, dy, dz) = if d[3] != 0.0 {
        (
            d[0] + cc * a.dcol[0] + rr * a.drow[0],
            d[1] + cc * a.dcol[1] + rr * a.drow[1],
            d[2] + cc * a.dcol[2] + rr * a.drow[2],
        )
    } else {
        (d[0], d[1], d[2])
    };
    let wx = a.mx[0] * dx + a.mx[1] * dy + a.mx[2] * dz;
    let wy = a.my[0] * dx + a.my[1] * dy + a.my[2] * dz;
    let wz = a.mz[0] * dx + a.mz[1] * dy + a.mz[2] * dz;
    let len_mm = (wx * wx + wy * wy + wz * wz).sqrt();
    let (mut t0, mut t1) = (a.trange[0], a.trange[1]);
    slab(ox, dx, a.lo[0], a.hi[0], &mut t0, &mut t1);
    slab(oy, dy, a.lo[1], a.hi[1], &mut t0, &mut t1);
    slab(oz, dz, a.lo[2], a.hi[2], &mut t0, &mut t1);
    let ctr = a.centre;
    let (mut sum, mut comp) = (0.0f32, 0.0f32);
    if model == MarchModel::Exact {
        if t0 < t1 {
            let (lo, hi) = (a.core_lo, a.core_hi);
            let mut ix = first_cell(ox + t0 * dx, ctr[0], lo[0], hi[0]);
            let mut iy = first_cell(oy + t0 * dy, ctr[1], lo[1], hi[1]);
            let mut iz = first_cell(oz + t0 * dz, ctr[2], lo[2], hi[2]);
            let step = |d: f32| if d > 0.0 { 1 } else { -1 };
            let (sx, sy, sz) = (step(dx), step(dy), step(dz));
            let mut t = t0;
            let steps = (hi[0] - lo[0]) + (hi[1] - lo[1]) + (hi[2] - lo[2]) + 3;
            for _ in 0..steps {
                let nx = next_boundary(ox, dx, ix, ctr[0]);
                let ny = next_boundary(oy, dy, iy, ctr[1]);
                let nz = next_boundary(oz, dz, iz, ctr[2]);
                let te = nx.min(ny).min(nz.min(t1));
                if te > t {
                    let v = voxel(
                        vol,
                        a.dims,
                        ix - a.origin[0],
                        iy - a.origin[1],
                        iz - a.origin[2],
                    );
                    sum = kahan_add(sum, v * (te - t), &mut comp);
                    t = te;
                }
                if te >= t1 {
                    break;
                }
                if nx <= te {
                    ix += sx;
                }
                if ny <= te {
                    iy += sy;
                }
                if nz <= te {
                    iz += sz;
                }
                if ix < lo[0]
                    || ix >= hi[0]
                    || iy < lo[1]
                    || iy >= hi[1]
                    || iz < lo[2]
                    || iz >= hi[2]
                {
                    break;
                }
            }
        }
        return sum * len_mm;
    }
    let trilinear = model == MarchModel::Trilinear;
    let dt = a.step_mm / len_mm;
    if t0 < t1 && dt > 0.0 {
        let k0 = (t0 / dt - 0.5).ceil() as i32;
        let k1 = (t1 / dt - 0.5).ceil() as i32;
        for k in k0..k1 {
            let t = (k as f32 + 0.5) * dt;
            let v = sample(
                vol,
                a,
                trilinear,
                (ox + t * dx) + ctr[0],
                (oy + t * dy) + ctr[1],
                (oz + t * dz) + ctr[2],
            );
            sum = kahan_add(sum, v, &mut comp);
        }
    }
    sum * a.step_mm
}

fn march_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let model = match define_int(l, "MODEL", 1)? {
        0 => MarchModel::Nearest,
        1 => MarchModel::Trilinear,
        2 => MarchModel::Exact,
        m => return Err(format!("MODEL={m} is not a march model")),
    };
    let a = MarchArgs {
        origin: l.i32x4(2)?,
        dims: l.i32x4(3)?,
        lo: l.f32x4(4)?,
        hi: l.f32x4(5)?,
        d00: l.f32x4(6)?,
        a00: l.f32x4(7)?,
        dcol: l.f32x4(8)?,
        drow: l.f32x4(9)?,
        mx: l.f32x4(10)?,
        my: l.f32x4(11)?,
        mz: l.f32x4(12)?,
        rect: l.i32x4(13)?,
        step_mm: l.f32(14)?,
        centre: l.f32x4(15)?,
        trange: l.f32x4(16)?,
        core_lo: l.i32x4(17)?,
        core_hi: l.i32x4(18)?,
    };
    let vol: &[f32] = l.take_f32(0)?;
    let tile = l.take_f32(1)?;
    let (rows, cols) = (a.rect[2].max(0) as usize, a.rect[3].max(0) as usize);
    if tile.len() < rows * cols {
        return Err(format!(
            "tile holds {} values, rect needs {}",
            tile.len(),
            rows * cols
        ));
    }
    let need =
        (a.dims[0].max(0) as usize) * (a.dims[1].max(0) as usize) * (a.dims[2].max(0) as usize);
    if vol.len() < need {
        return Err(format!(
            "brick holds {} voxels, dims need {need}",
            vol.len()
        ));
    }
    if rows == 0 || cols == 0 {
        return Ok(());
    }
    // Rows in parallel: the host queue and the simulated backend use this for whole images.
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(rows);
    let rows_per = rows.div_ceil(threads);
    std::thread::scope(|s| {
        for (chunk_i, chunk) in tile[..rows * cols].chunks_mut(rows_per * cols).enumerate() {
            let a = &a;
            s.spawn(move || {
                for (k, out) in chunk.iter_mut().enumerate() {
                    let r = (chunk_i * rows_per + k / cols) as i32;
                    *out = march_pixel(vol, a, model, r, (k % cols) as i32);
                }
            });
        }
    });
    Ok(())
}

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

fn hu_to_mu_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let mu = l.f32(2)?;
    map(l, |v| 0f32.max(mu * (1.0 + v / 1000.0)))
}
fn gain_offset_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (g, o) = (l.f32(2)?, l.f32(3)?);
    map(l, |v| v * g + o)
}
fn beer_lambert_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    map(l, |v| (-v).exp())
}
fn invert_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    map(l, |v| 1.0 - v)
}
fn window16_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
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
fn min_max_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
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
fn zero_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let n = l.u32(1)? as usize;
    let dst = l.take_f32(0)?;
    let n = n.min(dst.len());
    dst[..n].iter_mut().for_each(|v| *v = 0.0);
    Ok(())
}
fn accumulate_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let rect = l.i32x4(2)?;
    let cols = l.u32(3)? as usize;
    let image = l.take_f32(0)?;
    let tile = l.take_f32(1)?;
    let (r0, c0, h, w) = (
        rect[0] as usize,
        rect[1] as usize,
        rect[2] as usize,
        rect[3] as usize,
    );
    if (r0 + h) * cols > image.len() || c0 + w > cols || h * w > tile.len() {
        return Err(format!(
            "tile {rect:?} does not fit an image of {cols} columns"
        ));
    }
    for r in 0..h {
        let dst = &mut image[(r0 + r) * cols + c0..(r0 + r) * cols + c0 + w];
        for (d, s) in dst.iter_mut().zip(&tile[r * w..r * w + w]) {
            *d += *s;
        }
    }
    Ok(())
}
