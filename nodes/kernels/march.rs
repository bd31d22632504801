//! CPU mirror of kernels/march.cl.

use drr_engine::CpuLaunch;

use super::define_int;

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
    /// Occupancy blocks per axis; w = log2 of the block size.
    pub blocks: [i32; 4],
}

/// One view's rays, as march.cl's `views` buffer holds them (`VIEW_F4` float4s, in this order).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarchView {
    pub d00: [f32; 4],
    pub a00: [f32; 4],
    pub dcol: [f32; 4],
    pub drow: [f32; 4],
    pub mx: [f32; 4],
    pub my: [f32; 4],
    pub mz: [f32; 4],
    pub trange: [f32; 4],
}

impl MarchView {
    /// Floats per view in the `views` buffer (march.cl's VIEW_F4 float4s).
    pub const FLOATS: usize = 32;

    /// A view whose rays all miss (a brick this view does not see, in a batch that marches it
    /// for others): a parallel beam whose rays end before they start, so every pixel is 0.
    pub const MISS: MarchView = MarchView {
        d00: [1.0, 0.0, 0.0, 0.0],
        a00: [0.0; 4],
        dcol: [0.0; 4],
        drow: [0.0; 4],
        mx: [1.0, 0.0, 0.0, 0.0],
        my: [0.0, 1.0, 0.0, 0.0],
        mz: [0.0, 0.0, 1.0, 0.0],
        trange: [1.0, 0.0, f32::INFINITY, 0.0],
    };

    pub fn floats(&self) -> [f32; Self::FLOATS] {
        let mut out = [0f32; Self::FLOATS];
        let parts = [
            self.d00,
            self.a00,
            self.dcol,
            self.drow,
            self.mx,
            self.my,
            self.mz,
            self.trange,
        ];
        for (k, p) in parts.iter().enumerate() {
            out[4 * k..4 * k + 4].copy_from_slice(p);
        }
        out
    }

    fn from_floats(f: &[f32]) -> MarchView {
        let at = |k: usize| [f[4 * k], f[4 * k + 1], f[4 * k + 2], f[4 * k + 3]];
        MarchView {
            d00: at(0),
            a00: at(1),
            dcol: at(2),
            drow: at(3),
            mx: at(4),
            my: at(5),
            mz: at(6),
            trange: at(7),
        }
    }
}

impl MarchArgs {
    /// The per-view part of the arguments.
    pub fn view(&self) -> MarchView {
        MarchView {
            d00: self.d00,
            a00: self.a00,
            dcol: self.dcol,
            drow: self.drow,
            mx: self.mx,
            my: self.my,
            mz: self.mz,
            trange: self.trange,
        }
    }

    fn from_view(v: &MarchView) -> MarchArgs {
        MarchArgs {
            origin: [0; 4],
            dims: [0; 4],
            lo: [0.0; 4],
            hi: [0.0; 4],
            rect: [0; 4],
            step_mm: 0.0,
            centre: [0.0; 4],
            core_lo: [0; 4],
            core_hi: [0; 4],
            blocks: [0; 4],
            d00: v.d00,
            a00: v.a00,
            dcol: v.dcol,
            drow: v.drow,
            mx: v.mx,
            my: v.my,
            mz: v.mz,
            trange: v.trange,
        }
    }

    /// These arguments with another view's rays.
    pub fn with_view(&self, v: &MarchView) -> MarchArgs {
        MarchArgs {
            d00: v.d00,
            a00: v.a00,
            dcol: v.dcol,
            drow: v.drow,
            mx: v.mx,
            my: v.my,
            mz: v.mz,
            trange: v.trange,
            ..*self
        }
    }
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
    if x >= 0 && y >= 0 && z >= 0 && x + 1 < d[0] && y + 1 < d[1] && z + 1 < d[2] {
        // As march.cl: the whole footprint is stored, no bounds checks.
        let (sy, sz) = (d[0] as usize, d[0] as usize * d[1] as usize);
        let p = &vol[z as usize * sz + y as usize * sy + x as usize..];
        let c00 = p[0] + wx * (p[1] - p[0]);
        let c10 = p[sy] + wx * (p[sy + 1] - p[sy]);
        let c01 = p[sz] + wx * (p[sz + 1] - p[sz]);
        let c11 = p[sz + sy] + wx * (p[sz + sy + 1] - p[sz + sy]);
        let c0 = c00 + wy * (c10 - c00);
        let c1 = c01 + wy * (c11 - c01);
        return c0 + wz * (c1 - c0);
    }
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

/// Options of one launch beyond its arguments: the int16 scale, the accumulator and the
/// materials.
#[derive(Clone, Copy, Debug, Default)]
pub struct PixelOpts {
    pub vscale: Option<f32>,
    /// ACC_DOUBLE: accumulate in f64 instead of Kahan-compensated f32.
    pub acc_double: bool,
    /// MATERIALS: the voxels are HU less `base_hu`, summed as densities per material.
    pub materials: Option<MarchMaterialArgs>,
}

/// march.cl's MATERIALS arguments: M materials, HU bounds of the first M - 1 (upper,
/// inclusive), the density curve's knots, and the HU the voxels are stored relative to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarchMaterialArgs {
    pub channels: usize,
    pub upper_hu: [f32; 4],
    /// Knots: HU, g/cm³, slope to the next (`knots` of them, 2 to 4).
    pub knot_hu: [f32; 4],
    pub knot_rho: [f32; 4],
    pub knot_slope: [f32; 4],
    pub knots: i32,
    pub base_hu: f32,
}

impl MarchMaterialArgs {
    /// g/cm³ at `hu`, as march.cl's `mat_density`.
    pub fn density(&self, hu: f32) -> f32 {
        let (h, r, s) = (self.knot_hu, self.knot_rho, self.knot_slope);
        let mut k = 0;
        if self.knots > 2 && h[1] <= hu {
            k = 1;
        }
        if self.knots > 3 && h[2] <= hu {
            k = 2;
        }
        (r[k] + (hu - h[k]) * s[k]).max(0.0)
    }

    /// The material of `hu`, as march.cl's `mat_index`.
    pub fn material(&self, hu: f32) -> usize {
        let bounds = self.channels.clamp(1, 4) - 1;
        self.upper_hu[..bounds].iter().filter(|&&u| u < hu).count()
    }
}

/// The ray's sums, as march.cl's ACCUMULATE/RESULT (one per material with MATERIALS).
#[derive(Default)]
struct Acc {
    double: bool,
    acc: [f64; 4],
    sum: [f32; 4],
    comp: [f32; 4],
    materials: Option<MarchMaterialArgs>,
}

impl Acc {
    fn add_to(&mut self, m: usize, x: f32) {
        if self.double {
            self.acc[m] += x as f64;
        } else {
            self.sum[m] = kahan_add(self.sum[m], x, &mut self.comp[m]);
        }
    }
    #[cfg(test)]
    fn add(&mut self, x: f32) {
        self.add_to(0, x);
    }
    /// A sample's (stored) value v times `w` (the exact walk's length; 1 for a sample).
    fn add_value(&mut self, v: f32, w: Option<f32>) {
        match self.materials {
            None => self.add_to(0, w.map_or(v, |w| v * w)),
            Some(m) => {
                let hu = v + m.base_hu;
                let rho = m.density(hu);
                self.add_to(m.material(hu), w.map_or(rho, |w| rho * w));
            }
        }
    }
    /// A skipped empty stretch of `n` samples or `n` of the ray's parameter: base_hu's density
    /// for it (nothing without materials).
    fn add_empty(&mut self, n: f32) {
        if let Some(m) = self.materials {
            let rho = m.density(m.base_hu);
            self.add_to(m.material(m.base_hu), rho * n);
        }
    }
    fn result_of(&self, m: usize, scale: f32) -> f32 {
        if self.double {
            (self.acc[m] * scale as f64) as f32
        } else {
            self.sum[m] * scale
        }
    }
    #[cfg(test)]
    fn result(&self, scale: f32) -> f32 {
        self.result_of(0, scale)
    }
    fn results(&self, scale: f32) -> [f32; 4] {
        [0, 1, 2, 3].map(|m| self.result_of(m, scale))
    }
}

/// As march.cl's `kahan_add`: a compensation that is not finite (the sum overflowed) is
/// dropped, so the sum stays inf rather than turning NaN.
fn kahan_add(sum: f32, v: f32, comp: &mut f32) -> f32 {
    let y = v - *comp;
    let s = sum + y;
    let c = (s - sum) - y;
    *comp = if c.is_finite() { c } else { 0.0 };
    s
}

/// How far to move the anchor o along the ray o + t d, as march.cl's `reanchor`.
fn reanchor(ox: f32, oy: f32, oz: f32, dx: f32, dy: f32, dz: f32, far2: f32) -> f32 {
    let dd = dx * dx + dy * dy + dz * dz;
    let far = ox * ox + oy * oy + oz * oz > far2;
    if far && dd > 0.0 && dd < f32::INFINITY {
        -(ox * dx + oy * dy + oz * dz) / dd
    } else {
        0.0
    }
}

fn first_cell(x: f32, centre: f32, lo: i32, hi: i32) -> i32 {
    ((x + centre + 0.5).floor() as i32).clamp(lo, hi - 1)
}

fn face(o: f32, d: f32, r: f32, i: i32, centre: f32) -> f32 {
    if d == 0.0 {
        return f32::INFINITY;
    }
    let b = (i as f32 - centre) + if d > 0.0 { 0.5 } else { -0.5 };
    (b - o) * r
}

fn leave(o: f32, d: f32, lo: f32, hi: f32) -> f32 {
    if d > 0.0 {
        (hi - o) / d
    } else if d < 0.0 {
        (lo - o) / d
    } else {
        f32::INFINITY
    }
}

fn block_of(a: &MarchArgs, x: i32, y: i32, z: i32) -> (i32, i32, i32) {
    let s = a.blocks[3];
    (
        x.clamp(0, a.dims[0] - 1) >> s,
        y.clamp(0, a.dims[1] - 1) >> s,
        z.clamp(0, a.dims[2] - 1) >> s,
    )
}

/// The box (relative coordinates, per axis) of the empty blocks a ray in empty block `b` may
/// skip: occupancy -d says every block within d - 1 of it on each axis is empty (see
/// `occ_distance`). `half` is 0.5 for cell faces, 0 for the sampled models' voxel centres.
fn skip_cube(a: &MarchArgs, b: [i32; 3], occ: f32, half: f32) -> ([f32; 3], [f32; 3]) {
    let h = ((-occ) as i32 - 1).max(0);
    let bs = 1i32 << a.blocks[3];
    let lo = [0, 1, 2].map(|k| (a.origin[k] + (b[k] - h) * bs) as f32 - a.centre[k] - half);
    let hi = [0, 1, 2].map(|k| (a.origin[k] + (b[k] + h + 1) * bs) as f32 - a.centre[k] - half);
    (lo, hi)
}

/// One pixel of the march kernel and the samples (or cells) it visited.
pub fn march_pixel_counted(
    vol: &[f32],
    occ: &[f32],
    a: &MarchArgs,
    model: MarchModel,
    r: i32,
    c: i32,
    opts: PixelOpts,
) -> (f32, u64) {
    let (v, n) = march_pixel_planes(vol, occ, a, model, r, c, opts);
    (v[0], n)
}

/// One pixel of the march kernel, each material's sum (without materials, the first), and the
/// samples (or cells) it visited.
pub fn march_pixel_planes(
    vol: &[f32],
    occ: &[f32],
    a: &MarchArgs,
    model: MarchModel,
    r: i32,
    c: i32,
    opts: PixelOpts,
) -> ([f32; 4], u64) {
    let vscale = opts.vscale;
    let mut steps_taken = 0u64;
    let (cc, rr) = ((a.rect[1] + c) as f32, (a.rect[0] + r) as f32);
    let mut ox = a.a00[0] + cc * a.dcol[0] + rr * a.drow[0];
    let mut oy = a.a00[1] + cc * a.dcol[1] + rr * a.drow[1];
    let mut oz = a.a00[2] + cc * a.dcol[2] + rr * a.drow[2];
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
    // As march.cl: a far anchor moves to the ray's point nearest the centre.
    let ts = reanchor(ox, oy, oz, dx, dy, dz, a.trange[2]);
    ox += ts * dx;
    oy += ts * dy;
    oz += ts * dz;
    let (mut t0, mut t1) = (a.trange[0] - ts, a.trange[1] - ts);
    slab(ox, dx, a.lo[0], a.hi[0], &mut t0, &mut t1);
    slab(oy, dy, a.lo[1], a.hi[1], &mut t0, &mut t1);
    slab(oz, dz, a.lo[2], a.hi[2], &mut t0, &mut t1);
    let ctr = a.centre;
    let mut acc = Acc {
        double: opts.acc_double,
        materials: opts.materials,
        ..Acc::default()
    };
    if model == MarchModel::Exact {
        if t0 < t1 {
            // As march.cl: faces base + k * step, branch-free steps.
            let (lo, hi) = (a.core_lo, a.core_hi);
            let (rx, ry, rz) = (1.0 / dx, 1.0 / dy, 1.0 / dz);
            let step = |d: f32| if d > 0.0 { 1 } else { -1 };
            let (sx, sy, sz) = (step(dx), step(dy), step(dz));
            let g = |d: f32, r: f32| if d == 0.0 { 0.0 } else { r.abs() };
            let (gx, gy, gz) = (g(dx, rx), g(dy, ry), g(dz, rz));
            let mut t = t0;
            let shift = a.blocks[3];
            let mut ix = first_cell(ox + t * dx, ctr[0], lo[0], hi[0]);
            let mut iy = first_cell(oy + t * dy, ctr[1], lo[1], hi[1]);
            let mut iz = first_cell(oz + t * dz, ctr[2], lo[2], hi[2]);
            let (mut fx, mut fy, mut fz) = (
                face(ox, dx, rx, ix, ctr[0]),
                face(oy, dy, ry, iy, ctr[1]),
                face(oz, dz, rz, iz, ctr[2]),
            );
            let (mut kx, mut ky, mut kz) = (0f32, 0f32, 0f32);
            let mut checked = -1i32;
            let steps = (hi[0] - lo[0]) + (hi[1] - lo[1]) + (hi[2] - lo[2]) + 3;
            for _ in 0..steps {
                let (lx, ly, lz) = (ix - a.origin[0], iy - a.origin[1], iz - a.origin[2]);
                let b = ((lz >> shift) * a.blocks[1] + (ly >> shift)) * a.blocks[0] + (lx >> shift);
                if b != checked {
                    let o = occ[b as usize];
                    if o <= 0.0 {
                        let (lo_f, hi_f) =
                            skip_cube(a, [lx >> shift, ly >> shift, lz >> shift], o, 0.5);
                        let tb = leave(ox, dx, lo_f[0], hi_f[0])
                            .min(leave(oy, dy, lo_f[1], hi_f[1]))
                            .min(leave(oz, dz, lo_f[2], hi_f[2]));
                        if tb >= t1 {
                            acc.add_empty((t1 - t).max(0.0));
                            break;
                        }
                        if tb > t {
                            acc.add_empty(tb - t);
                            t = tb;
                            ix = first_cell(ox + t * dx, ctr[0], lo[0], hi[0]);
                            iy = first_cell(oy + t * dy, ctr[1], lo[1], hi[1]);
                            iz = first_cell(oz + t * dz, ctr[2], lo[2], hi[2]);
                            fx = face(ox, dx, rx, ix, ctr[0]);
                            fy = face(oy, dy, ry, iy, ctr[1]);
                            fz = face(oz, dz, rz, iz, ctr[2]);
                            (kx, ky, kz) = (0.0, 0.0, 0.0);
                            continue;
                        }
                    } else {
                        checked = b;
                    }
                }
                let (nx, ny, nz) = (fx + kx * gx, fy + ky * gy, fz + kz * gz);
                let te = nx.min(ny).min(nz.min(t1));
                let mut v = vol[((lz as usize) * a.dims[1] as usize + ly as usize)
                    * a.dims[0] as usize
                    + lx as usize];
                if let Some(q) = vscale {
                    v *= q;
                }
                acc.add_value(v, Some((te - t).max(0.0)));
                steps_taken += 1;
                t = t.max(te);
                if te >= t1 {
                    break;
                }
                let (mx, my, mz) = ((nx <= te) as i32, (ny <= te) as i32, (nz <= te) as i32);
                ix += mx * sx;
                iy += my * sy;
                iz += mz * sz;
                kx += mx as f32;
                ky += my as f32;
                kz += mz as f32;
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
        return (acc.results(len_mm), steps_taken);
    }
    let trilinear = model == MarchModel::Trilinear;
    let dt = a.step_mm / len_mm;
    if t0 < t1 && dt > 0.0 {
        let k0 = (t0 / dt - 0.5).ceil() as i32;
        let k1 = (t1 / dt - 0.5).ceil() as i32;
        let mut k = k0;
        while k < k1 {
            let t = (k as f32 + 0.5) * dt;
            let (px, py, pz) = (
                (ox + t * dx) + ctr[0],
                (oy + t * dy) + ctr[1],
                (oz + t * dz) + ctr[2],
            );
            let (lx, ly, lz) = (
                px.floor() as i32 - a.origin[0],
                py.floor() as i32 - a.origin[1],
                pz.floor() as i32 - a.origin[2],
            );
            let (cx, cy, cz) = block_of(a, lx, ly, lz);
            let o = occ[((cz * a.blocks[1] + cy) * a.blocks[0] + cx) as usize];
            if o <= 0.0 {
                // Skip to the first sample past the empty blocks (as march.cl does).
                let (lo_f, hi_f) = skip_cube(a, [cx, cy, cz], o, 0.0);
                let tb = leave(ox, dx, lo_f[0], hi_f[0])
                    .min(leave(oy, dy, lo_f[1], hi_f[1]))
                    .min(leave(oz, dz, lo_f[2], hi_f[2]));
                let kn = if tb < t1 {
                    (tb / dt - 0.5).ceil() as i32
                } else {
                    k1
                };
                acc.add_empty((kn.max(k + 1).min(k1) - k) as f32);
                k = kn.max(k + 1);
                continue;
            }
            let mut v = sample(vol, a, trilinear, px, py, pz);
            if let Some(q) = vscale {
                v *= q;
            }
            acc.add_value(v, None);
            steps_taken += 1;
            k += 1;
        }
    }
    (acc.results(a.step_mm), steps_taken)
}

/// One pixel of the march kernel: the line integral of this brick along the pixel's ray.
pub fn march_pixel(
    vol: &[f32],
    occ: &[f32],
    a: &MarchArgs,
    model: MarchModel,
    r: i32,
    c: i32,
) -> f32 {
    march_pixel_counted(vol, occ, a, model, r, c, PixelOpts::default()).0
}

pub(crate) fn march_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let model = match define_int(l, "MODEL", 1)? {
        0 => MarchModel::Nearest,
        1 => MarchModel::Trilinear,
        2 => MarchModel::Exact,
        m => return Err(format!("MODEL={m} is not a march model")),
    };
    // The brick's arguments; each view's rays replace the zeros below (see MarchView).
    let a = MarchArgs {
        origin: l.i32x4(2)?,
        dims: l.i32x4(3)?,
        lo: l.f32x4(4)?,
        hi: l.f32x4(5)?,
        rect: l.i32x4(8)?,
        step_mm: l.f32(9)?,
        centre: l.f32x4(10)?,
        core_lo: l.i32x4(11)?,
        core_hi: l.i32x4(12)?,
        blocks: l.i32x4(14)?,
        ..MarchArgs::from_view(&MarchView::MISS)
    };
    let nviews = l.i32(7)?.max(0) as usize;
    let views: Vec<MarchArgs> = {
        let f: &[f32] = l.take_f32(6)?;
        if f.len() < nviews * MarchView::FLOATS {
            return Err(format!(
                "views holds {} floats, {nviews} views need {}",
                f.len(),
                nviews * MarchView::FLOATS
            ));
        }
        f.chunks_exact(MarchView::FLOATS)
            .take(nviews)
            .map(|v| a.with_view(&MarchView::from_floats(v)))
            .collect()
    };
    let storage = define_int(l, "STORAGE", 0)?;
    let image = define_int(l, "SAMPLER", 0)? == 1;
    let acc_double = define_int(l, "ACC_DOUBLE", 0)? != 0;
    // [0]: the int16 scale; [1]: a material march's base_hu.
    let qscale_buf: &[f32] = l.take_f32(15)?;
    let qscale = qscale_buf.first().copied().unwrap_or(0.0);
    let base_hu = qscale_buf.get(1).copied().unwrap_or(0.0);
    let raw = l.take(0)?;
    // The voxels as the kernel sees them before scaling: int16 as integers from a buffer, as
    // value / 32767 (snorm) from an image; half exactly widened.
    let decoded: Vec<f32>;
    let (vol, vscale): (&[f32], Option<f32>) = match storage {
        0 => (
            bytemuck::try_cast_slice(raw).map_err(|e| format!("brick: {e}"))?,
            None,
        ),
        1 => {
            let q: &[i16] = bytemuck::try_cast_slice(raw).map_err(|e| format!("brick: {e}"))?;
            decoded = if image {
                q.iter().map(|&v| (v as f32 / 32767.0).max(-1.0)).collect()
            } else {
                q.iter().map(|&v| v as f32).collect()
            };
            (
                &decoded,
                Some(if image { qscale } else { qscale / 32767.0 }),
            )
        }
        2 => {
            let h: &[u16] = bytemuck::try_cast_slice(raw).map_err(|e| format!("brick: {e}"))?;
            decoded = h
                .iter()
                .map(|&b| half::f16::from_bits(b).to_f32())
                .collect();
            (&decoded, None)
        }
        s => return Err(format!("STORAGE={s} is not a storage")),
    };
    let materials = match define_int(l, "MATERIALS", 0)? {
        0 => None,
        m @ 1..=4 => Some(MarchMaterialArgs {
            channels: m as usize,
            upper_hu: l.f32x4(16)?,
            knot_hu: l.f32x4(17)?,
            knot_rho: l.f32x4(18)?,
            knot_slope: l.f32x4(19)?,
            knots: l.i32x4(20)?[0],
            base_hu,
        }),
        m => return Err(format!("MATERIALS={m}: 0 to 4")),
    };
    let planes = materials.map_or(1, |m| m.channels);
    let opts = PixelOpts {
        vscale,
        acc_double,
        materials,
    };
    let occ: &[f32] = l.take_f32(13)?;
    let nblocks: usize = a.blocks[..3].iter().map(|&b| b.max(0) as usize).product();
    if occ.len() < nblocks {
        return Err(format!(
            "occupancy holds {} blocks, {nblocks} needed",
            occ.len()
        ));
    }
    let tile = l.take_f32(1)?;
    let (rows, cols) = (a.rect[2].max(0) as usize, a.rect[3].max(0) as usize);
    let plane = nviews * rows * cols;
    if tile.len() < plane * planes {
        return Err(format!(
            "tile holds {} values, {planes} planes of {nviews} views of rect need {}",
            tile.len(),
            plane * planes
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
    if rows == 0 || cols == 0 || nviews == 0 {
        return Ok(());
    }
    // Rows (of every view's tile, view after view) in parallel: the host queue and the
    // simulated backend use this for whole images.
    let work = &l.work;
    let all_rows = nviews * rows;
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(all_rows);
    let rows_per = all_rows.div_ceil(threads);
    // Each pixel's planes, then scattered into the tile's planes (plane m at m * plane).
    let mut values = vec![[0f32; 4]; all_rows * cols];
    std::thread::scope(|s| {
        for (chunk_i, chunk) in values.chunks_mut(rows_per * cols).enumerate() {
            let views = &views;
            s.spawn(move || {
                let mut samples = 0u64;
                for (k, out) in chunk.iter_mut().enumerate() {
                    let row = chunk_i * rows_per + k / cols;
                    let (v, r) = (row / rows, (row % rows) as i32);
                    let (value, n) =
                        march_pixel_planes(vol, occ, &views[v], model, r, (k % cols) as i32, opts);
                    *out = value;
                    samples += n;
                }
                work.fetch_add(samples, std::sync::atomic::Ordering::Relaxed);
            });
        }
    });
    for (m, dst) in tile[..plane * planes].chunks_exact_mut(plane).enumerate() {
        for (d, v) in dst.iter_mut().zip(&values) {
            *d = v[m];
        }
    }
    Ok(())
}

/// CPU mirror of `occupancy` in march.cl.
pub(crate) fn occupancy_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let dims = l.i32x4(1)?;
    let blocks = l.i32x4(3)?;
    let offset = l.f32(4)?;
    let vol: &[f32] = l.take_f32(0)?;
    let occ = l.take_f32(2)?;
    let (nx, ny, nz) = (
        dims[0].max(0) as usize,
        dims[1].max(0) as usize,
        dims[2].max(0) as usize,
    );
    let (bx, by, bz) = (
        blocks[0].max(0) as usize,
        blocks[1].max(0) as usize,
        blocks[2].max(0) as usize,
    );
    if vol.len() < nx * ny * nz || occ.len() < bx * by * bz {
        return Err("occupancy: buffers smaller than their dims".into());
    }
    let s = 1usize << blocks[3];
    for k in 0..bz {
        for j in 0..by {
            for i in 0..bx {
                let mut m = 0f32;
                for z in k * s..(k * s + s + 1).min(nz) {
                    for y in j * s..(j * s + s + 1).min(ny) {
                        let row = (z * ny + y) * nx;
                        for &v in &vol[row + i * s..row + (i * s + s + 1).min(nx)] {
                            m = m.max((v - offset).abs());
                        }
                    }
                }
                occ[(k * by + j) * bx + i] = m;
            }
        }
    }
    Ok(())
}

/// CPU mirror of `occ_distance` in march.cl: one pass of the separable Chebyshev distance
/// from empty blocks to the nearest occupied one.
pub(crate) fn occ_distance_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    const FAR_BLOCKS: f32 = 65536.0;
    let blocks = l.i32x4(2)?;
    let (axis, pass) = (l.i32(3)?, l.i32(4)?);
    let src: &[f32] = l.take_f32(0)?;
    let dst = l.take_f32(1)?;
    let n3 = [0, 1, 2].map(|k| blocks[k].max(0) as usize);
    let total = n3[0] * n3[1] * n3[2];
    if src.len() < total || dst.len() < total || !(0..3).contains(&axis) {
        return Err("occ_distance: buffers smaller than their blocks, or a bad axis".into());
    }
    let a = axis as usize;
    let stride = [1, n3[0], n3[0] * n3[1]][a];
    for z in 0..n3[2] {
        for y in 0..n3[1] {
            for x in 0..n3[0] {
                let p = [x, y, z][a];
                let me = (z * n3[1] + y) * n3[0] + x;
                let base = me - p * stride;
                let mut best = FAR_BLOCKS;
                for q in 0..n3[a] {
                    let v = src[base + q * stride];
                    let d = if pass == 0 {
                        if v > 0.0 { 0.0 } else { FAR_BLOCKS }
                    } else {
                        v
                    };
                    best = best.min((p as f32 - q as f32).abs().max(d));
                }
                if pass != 2 {
                    dst[me] = best;
                } else if dst[me] <= 0.0 || dst[me].is_nan() {
                    dst[me] = -best;
                }
            }
        }
    }
    Ok(())
}

/// CPU mirror of `abs_max` in march.cl.
pub(crate) fn abs_max_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let n = l.u32(1)? as usize;
    let occ = l.take_f32(0)?;
    let q = l.take_f32(2)?;
    q[0] = occ[..n.min(occ.len())].iter().fold(0f32, |m, &v| m.max(v));
    Ok(())
}

/// CPU mirror of `quantize` in march.cl.
pub(crate) fn quantize_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let storage = define_int(l, "STORAGE", 0)?;
    let n = l.u32(2)? as usize;
    let offset = l.f32(4)?;
    let src: &[f32] = l.take_f32(0)?;
    let dst = l.take(1)?;
    let m = l.take_f32(3)?.first().copied().unwrap_or(0.0);
    let shifted: Vec<f32> = src[..n.min(src.len())].iter().map(|v| v - offset).collect();
    let src = shifted.as_slice();
    if src.len() < n {
        return Err(format!("quantize: {} values for n = {n}", src.len()));
    }
    match storage {
        1 => {
            let d: &mut [i16] = bytemuck::try_cast_slice_mut(dst).map_err(|e| e.to_string())?;
            for (d, &v) in d.iter_mut().zip(&src[..n]) {
                *d = if m > 0.0 {
                    (v / m * 32767.0).round_ties_even().clamp(-32767.0, 32767.0) as i16
                } else {
                    0
                };
            }
        }
        2 => {
            let d: &mut [u16] = bytemuck::try_cast_slice_mut(dst).map_err(|e| e.to_string())?;
            for (d, &v) in d.iter_mut().zip(&src[..n]) {
                *d = half::f16::from_f32(v).to_bits();
            }
        }
        _ => {
            let d: &mut [f32] = bytemuck::try_cast_slice_mut(dst).map_err(|e| e.to_string())?;
            d[..n].copy_from_slice(&src[..n]);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use drr_engine::MemDesc;
    use drr_engine::kernel::CpuArg;

    fn pass(src: &mut [f32], dst: &mut [f32], blocks: [i32; 4], axis: i32) {
        let n = src.len();
        let args = vec![
            CpuArg::Mem {
                desc: MemDesc::buffer_f32(n),
                bytes: Some(bytemuck::cast_slice_mut(src)),
            },
            CpuArg::Mem {
                desc: MemDesc::buffer_f32(n),
                bytes: Some(bytemuck::cast_slice_mut(dst)),
            },
            CpuArg::I32x4(blocks),
            CpuArg::I32(axis),
            CpuArg::I32(axis),
        ];
        occ_distance_cpu(&mut CpuLaunch::new([1, 1, 1], &[], args)).unwrap();
    }

    /// A compensated sum that overflows stays inf; it never turns NaN (the compensation would be
    /// inf - inf on the next sample), whatever follows.
    #[test]
    fn compensated_sum_overflows_to_inf_not_nan() {
        let mut acc = Acc::default();
        for _ in 0..10 {
            acc.add(2e38);
        }
        assert_eq!(acc.result(1.0), f32::INFINITY);
        acc.add(1.0);
        acc.add(0.0);
        assert_eq!(acc.result(0.5), f32::INFINITY);
        // And below overflow it is still compensated: 1 + 1e4 x 1e-8 (a plain f32 sum stays 1).
        let mut acc = Acc::default();
        acc.add(1.0);
        for _ in 0..10_000 {
            acc.add(1e-8);
        }
        assert!(
            (acc.result(1.0) as f64 - 1.0001).abs() < 1e-7,
            "{}",
            acc.result(1.0)
        );
    }

    /// The three separable passes give every empty block minus its Chebyshev distance to the
    /// nearest occupied block (brute force), and leave occupied blocks as they were.
    #[test]
    fn distances_are_chebyshev() {
        let b = [7usize, 5, 4];
        let n = b[0] * b[1] * b[2];
        let occupied = |i: usize| i % 11 == 3 || i == 17;
        let mut occ: Vec<f32> = (0..n)
            .map(|i| if occupied(i) { 1.0 + i as f32 } else { 0.0 })
            .collect();
        let orig = occ.clone();
        let (mut dx, mut dxy) = (vec![0f32; n], vec![0f32; n]);
        let blocks = [b[0] as i32, b[1] as i32, b[2] as i32, 0];
        pass(&mut occ.clone(), &mut dx, blocks, 0);
        pass(&mut dx, &mut dxy, blocks, 1);
        pass(&mut dxy, &mut occ, blocks, 2);
        let at = |i: usize| [i % b[0], i / b[0] % b[1], i / (b[0] * b[1])];
        for i in 0..n {
            if occupied(i) {
                assert_eq!(occ[i], orig[i]);
                continue;
            }
            let p = at(i);
            let d = (0..n)
                .filter(|&j| occupied(j))
                .map(|j| {
                    let q = at(j);
                    (0..3).map(|k| p[k].abs_diff(q[k])).max().unwrap()
                })
                .min()
                .unwrap();
            assert_eq!(occ[i], -(d as f32), "block {p:?}");
        }
    }
}
