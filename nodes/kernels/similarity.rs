//! CPU mirrors of kernels/similarity.cl: the same work-items, the same order of f32 operations
//! (grid-stride sums per item, then the work-group's tree), so the simulated backend, the host
//! queue and an OpenCL device give the same partial sums to rounding.

use drr_engine::CpuLaunch;

/// Pixels averaged into the moving image's shift (`SHIFT_SAMPLES`).
const SHIFT_SAMPLES: usize = 16;
const MOMENTS: usize = 6;

fn define(l: &CpuLaunch<'_>, name: &str, default: &str) -> Result<usize, String> {
    let v: usize = l
        .define_or(name, default)
        .parse()
        .map_err(|e| format!("{name}: {e}"))?;
    if v == 0 {
        return Err(format!("{name} must be positive"));
    }
    Ok(v)
}

/// The launch's work-group size `WG`, checked against its global size.
fn work_group(l: &CpuLaunch<'_>) -> Result<usize, String> {
    let wg = define(l, "WG", "128")?;
    if !wg.is_power_of_two() || l.global[0] % wg != 0 {
        return Err(format!(
            "global size {} is not a multiple of WG {wg} (a power of two)",
            l.global[0]
        ));
    }
    Ok(wg)
}

/// `shift_of`: the mean of SHIFT_SAMPLES pixels spread over the image.
pub fn shift_of(x: &[f32], n: usize) -> f32 {
    let mut s = 0f32;
    for k in 0..SHIFT_SAMPLES {
        s += x[((2 * k + 1) * n) / (2 * SHIFT_SAMPLES)];
    }
    s / SHIFT_SAMPLES as f32
}

/// `global_moments`: the groups' partial sets added in order.
fn global_moments(out: &[f32], at: usize, groups: usize) -> [f32; MOMENTS] {
    let mut s = [0f32; MOMENTS];
    for g in 0..groups {
        for k in 0..MOMENTS {
            s[k] += out[at + g * MOMENTS + k];
        }
    }
    s
}

/// The work-group tree of the kernels: `span` halving, item `l` adding item `l + span`.
fn tree(values: &mut [f32], op: impl Fn(f32, f32) -> f32) -> f32 {
    let mut span = values.len() / 2;
    while span > 0 {
        for l in 0..span {
            values[l] = op(values[l], values[l + span]);
        }
        span /= 2;
    }
    values[0]
}

/// `buffer[at..]`: a view's part of a batch's buffer (the kernels' `moving += moving_at`).
fn from<'a>(what: &str, buffer: &'a mut [f32], at: usize) -> Result<&'a mut [f32], String> {
    let len = buffer.len();
    buffer
        .get_mut(at..)
        .ok_or_else(|| format!("{what}: offset {at} past its {len} values"))
}

fn check_len(what: &str, have: usize, need: usize) -> Result<(), String> {
    if have < need {
        return Err(format!(
            "{what}: {have} values where the launch reads {need}"
        ));
    }
    Ok(())
}

/// `moments(moving, data, target_at, weight_at, n, shift_moving, b0, out, out_at, moving_at)`.
pub(crate) fn moments_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let wg = work_group(l)?;
    let (target_at, weight_at, n) = (l.u32(2)? as usize, l.u32(3)? as usize, l.u32(4)? as usize);
    let (shift, b0, out_at) = (l.u32(5)? != 0, l.f32(6)?, l.u32(8)? as usize);
    let moving_at = l.u32(9)? as usize;
    let stride = l.global[0];
    let moving = from("moments: moving", l.take_f32(0)?, moving_at)?;
    let data = l.take_f32(1)?;
    let out = l.take_f32(7)?;
    let groups = stride / wg;
    check_len("moments: moving", moving.len(), n)?;
    check_len("moments: data", data.len(), target_at.max(weight_at) + n)?;
    check_len("moments: out", out.len(), out_at + groups * MOMENTS)?;
    let a0 = if shift { shift_of(moving, n) } else { 0.0 };
    let mut scratch = vec![[0f32; MOMENTS]; wg];
    for g in 0..groups {
        for (lid, s) in scratch.iter_mut().enumerate() {
            *s = [0.0; MOMENTS];
            let mut i = g * wg + lid;
            while i < n {
                let w = data[weight_at + i];
                let a = moving[i] - a0;
                let b = data[target_at + i] - b0;
                let (wa, wb) = (w * a, w * b);
                s[0] += w;
                s[1] += wa;
                s[2] += wb;
                s[3] += wa * a;
                s[4] += wb * b;
                s[5] += wa * b;
                i += stride;
            }
        }
        for k in 0..MOMENTS {
            let mut column: Vec<f32> = scratch.iter().map(|s| s[k]).collect();
            out[out_at + g * MOMENTS + k] = tree(&mut column, |a, b| a + b);
        }
    }
    l.add_work(n as u64);
    Ok(())
}

/// `sobel(image, rows, cols, gx, gy, image_at, gradient_at)` (the order of additions of
/// `metric::sobel`, in f32).
pub(crate) fn sobel_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (rows, cols) = (l.u32(1)? as usize, l.u32(2)? as usize);
    let (image_at, gradient_at) = (l.u32(5)? as usize, l.u32(6)? as usize);
    let image = from("sobel: image", l.take_f32(0)?, image_at)?;
    let gx = from("sobel: gx", l.take_f32(3)?, gradient_at)?;
    let gy = from("sobel: gy", l.take_f32(4)?, gradient_at)?;
    let n = rows * cols;
    check_len("sobel: image", image.len(), n)?;
    check_len("sobel: gradients", gx.len().min(gy.len()), n)?;
    let at = |r: usize, c: usize| image[r * cols + c];
    for r in 0..rows {
        for c in 0..cols {
            let i = r * cols + c;
            if r == 0 || c == 0 || r + 1 == rows || c + 1 == cols {
                gx[i] = 0.0;
                gy[i] = 0.0;
                continue;
            }
            gx[i] = (at(r - 1, c + 1) + 2.0 * at(r, c + 1) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r, c - 1) + at(r + 1, c - 1));
            gy[i] = (at(r + 1, c - 1) + 2.0 * at(r + 1, c) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r - 1, c) + at(r - 1, c + 1));
        }
    }
    l.add_work(n as u64);
    Ok(())
}

/// `patch_ncc(moving, data, target_at, weight_at, cols, size, corners, corners_at, patches,
/// eps_rel, eps_b, moments_at, moment_groups, out, patch_at, moving_at)`.
pub(crate) fn patch_ncc_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let wg = work_group(l)?;
    let (target_at, weight_at) = (l.u32(2)? as usize, l.u32(3)? as usize);
    let (cols, size) = (l.u32(4)? as usize, l.u32(5)? as usize);
    let (corners_at, patches) = (l.u32(7)? as usize, l.u32(8)? as usize);
    let (eps_rel, eps_b) = (l.f32(9)?, l.f32(10)?);
    let (moments_at, moment_groups) = (l.u32(11)? as usize, l.u32(12)? as usize);
    let (patch_at, moving_at) = (l.u32(14)? as usize, l.u32(15)? as usize);
    let stride = l.global[0];
    let groups = stride / wg;
    let moving = from("patch_ncc: moving", l.take_f32(0)?, moving_at)?;
    let data = l.take_f32(1)?;
    let corners: &[u32] =
        bytemuck::try_cast_slice(l.take(6)?).map_err(|e| format!("patch_ncc: corners: {e}"))?;
    let out = l.take_f32(13)?;
    check_len("patch_ncc: corners", corners.len(), corners_at + patches)?;
    check_len(
        "patch_ncc: out",
        out.len(),
        (patch_at + groups).max(moments_at + moment_groups * MOMENTS),
    )?;
    let m = global_moments(out, moments_at, moment_groups);
    let var_a = if m[0] > 0.0 {
        0f32.max((m[3] - m[1] * m[1] / m[0]) / m[0])
    } else {
        0.0
    };
    let eps_a = eps_rel * var_a;
    let last = corners
        .get(corners_at..corners_at + patches)
        .and_then(|c| c.iter().max())
        .map_or(0, |&c| c as usize + (size - 1) * (cols + 1) + 1);
    check_len("patch_ncc: moving", moving.len(), last)?;
    check_len(
        "patch_ncc: data",
        data.len(),
        target_at.max(weight_at) + last,
    )?;
    let mut scratch = vec![0f32; wg];
    for g in 0..groups {
        for (lid, slot) in scratch.iter_mut().enumerate() {
            let mut sum = 0f32;
            let mut p = g * wg + lid;
            while p < patches && eps_a > 0.0 {
                let corner = corners[corners_at + p] as usize;
                let (mut sw, mut sa, mut sb) = (0f32, 0f32, 0f32);
                for r in 0..size {
                    for c in 0..size {
                        let i = corner + r * cols + c;
                        let w = data[weight_at + i];
                        sw += w;
                        sa += w * moving[i];
                        sb += w * data[target_at + i];
                    }
                }
                let (pa, pb) = (sa / sw, sb / sw);
                let (mut cov, mut va, mut vb) = (0f32, 0f32, 0f32);
                for r in 0..size {
                    for c in 0..size {
                        let i = corner + r * cols + c;
                        let w = data[weight_at + i];
                        let da = moving[i] - pa;
                        let db = data[target_at + i] - pb;
                        cov += w * da * db;
                        va += w * da * da;
                        vb += w * db * db;
                    }
                }
                sum += (cov / sw) / ((va / sw + eps_a) * (vb / sw + eps_b)).sqrt();
                p += stride;
            }
            *slot = sum;
        }
        out[patch_at + g] = tree(&mut scratch, |a, b| a + b);
    }
    l.add_work((patches * size * size * 2) as u64);
    Ok(())
}

/// `masked_range(moving, data, weight_at, n, out, range_at, moving_at)`.
pub(crate) fn masked_range_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let wg = work_group(l)?;
    let (weight_at, n, range_at) = (l.u32(2)? as usize, l.u32(3)? as usize, l.u32(5)? as usize);
    let moving_at = l.u32(6)? as usize;
    let stride = l.global[0];
    let groups = stride / wg;
    let moving = from("masked_range: moving", l.take_f32(0)?, moving_at)?;
    let data = l.take_f32(1)?;
    let out = l.take_f32(4)?;
    check_len("masked_range: moving", moving.len(), n)?;
    check_len("masked_range: data", data.len(), weight_at + n)?;
    check_len("masked_range: out", out.len(), range_at + 2 * groups)?;
    let (mut lo, mut hi) = (vec![0f32; wg], vec![0f32; wg]);
    for g in 0..groups {
        for lid in 0..wg {
            let (mut a, mut b) = (f32::INFINITY, f32::NEG_INFINITY);
            let mut i = g * wg + lid;
            while i < n {
                if data[weight_at + i] > 0.0 {
                    a = a.min(moving[i]);
                    b = b.max(moving[i]);
                }
                i += stride;
            }
            lo[lid] = a;
            hi[lid] = b;
        }
        out[range_at + 2 * g] = tree(&mut lo, f32::min);
        out[range_at + 2 * g + 1] = tree(&mut hi, f32::max);
    }
    l.add_work(n as u64);
    Ok(())
}

/// `bspline3` in f32, as the kernel writes it.
pub fn bspline3(u: f32) -> f32 {
    let u = u.abs();
    if u < 1.0 {
        (4.0 - 6.0 * u * u + 3.0 * u * u * u) / 6.0
    } else if u < 2.0 {
        let v = 2.0 - u;
        v * v * v / 6.0
    } else {
        0.0
    }
}

fn first_bin(t: f32, bins: usize) -> usize {
    ((t.floor() as i32) - 1).clamp(0, bins as i32 - 4) as usize
}

/// `joint_histogram(moving, data, tbin_at, weight_at, n, chunk, out, range_at, range_groups,
/// partials, moving_at, partials_at)`: one group per `chunk` pixels, BINS items each owning a
/// histogram row.
pub(crate) fn joint_histogram_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let bins = define(l, "BINS", "32")?;
    if bins < 4 || l.global[0] % bins != 0 {
        return Err(format!(
            "joint_histogram: global size {} for {bins} bins",
            l.global[0]
        ));
    }
    let (tbin_at, weight_at) = (l.u32(2)? as usize, l.u32(3)? as usize);
    let (n, chunk) = (l.u32(4)? as usize, l.u32(5)? as usize);
    let (range_at, range_groups) = (l.u32(7)? as usize, l.u32(8)? as usize);
    let (moving_at, partials_at) = (l.u32(10)? as usize, l.u32(11)? as usize);
    let groups = l.global[0] / bins;
    let moving = from("joint_histogram: moving", l.take_f32(0)?, moving_at)?;
    let data = l.take_f32(1)?;
    let out = l.take_f32(6)?;
    let partials = from("joint_histogram: partials", l.take_f32(9)?, partials_at)?;
    let cells = bins * bins;
    check_len("joint_histogram: moving", moving.len(), n)?;
    check_len(
        "joint_histogram: data",
        data.len(),
        tbin_at.max(weight_at) + n,
    )?;
    check_len(
        "joint_histogram: out",
        out.len(),
        range_at + 2 * range_groups,
    )?;
    check_len("joint_histogram: partials", partials.len(), groups * cells)?;
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for g in 0..range_groups {
        lo = lo.min(out[range_at + 2 * g]);
        hi = hi.max(out[range_at + 2 * g + 1]);
    }
    let span = hi - lo;
    for g in 0..groups {
        let h = &mut partials[g * cells..(g + 1) * cells];
        h.fill(0.0);
        let begin = g * chunk;
        for i in begin..n.min(begin + chunk) {
            let w = data[weight_at + i];
            if w <= 0.0 {
                continue;
            }
            let ta = if span > 0.0 {
                ((moving[i] - lo) / span).clamp(0.0, 1.0) * (bins - 3) as f32 + 1.0
            } else {
                1.0
            };
            let ka = first_bin(ta, bins);
            let tb = data[tbin_at + i];
            let kb = first_bin(tb, bins);
            // Item p = ka + d owns row p.
            for p in ka..ka + 4 {
                let wa = w * bspline3(p as f32 - ta);
                for j in 0..4 {
                    h[p * bins + kb + j] += wa * bspline3((kb + j) as f32 - tb);
                }
            }
        }
    }
    l.add_work((n * 16) as u64);
    Ok(())
}

/// `hist_reduce(partials, groups, cells, out, hist_at, partials_at)`.
pub(crate) fn hist_reduce_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (groups, cells, hist_at) = (l.u32(1)? as usize, l.u32(2)? as usize, l.u32(4)? as usize);
    let partials_at = l.u32(5)? as usize;
    let partials = from("hist_reduce: partials", l.take_f32(0)?, partials_at)?;
    let out = l.take_f32(3)?;
    check_len("hist_reduce: partials", partials.len(), groups * cells)?;
    check_len("hist_reduce: out", out.len(), hist_at + cells)?;
    for k in 0..cells {
        let mut s = 0f32;
        for g in 0..groups {
            s += partials[g * cells + k];
        }
        out[hist_at + k] = s;
    }
    l.add_work((groups * cells) as u64);
    Ok(())
}

/// `residual(moving, data, target_at, weight_at, n, b0, moments_at, moment_groups, out,
/// residual_at, moving_at)`.
pub(crate) fn residual_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (target_at, weight_at, n) = (l.u32(2)? as usize, l.u32(3)? as usize, l.u32(4)? as usize);
    let b0 = l.f32(5)?;
    let (moments_at, moment_groups) = (l.u32(6)? as usize, l.u32(7)? as usize);
    let (residual_at, moving_at) = (l.u32(9)? as usize, l.u32(10)? as usize);
    let moving = from("residual: moving", l.take_f32(0)?, moving_at)?;
    let data = l.take_f32(1)?;
    let out = l.take_f32(8)?;
    check_len("residual: moving", moving.len(), n)?;
    check_len("residual: data", data.len(), target_at.max(weight_at) + n)?;
    check_len("residual: out", out.len(), residual_at + n)?;
    let m = global_moments(out, moments_at, moment_groups);
    let a0 = shift_of(moving, n);
    let w = if m[0] > 0.0 { m[0] } else { 1.0 };
    let (mean_a, mean_b) = (m[1] / w, m[2] / w);
    let sd_a = 0f32.max(m[3] / w - mean_a * mean_a).sqrt();
    let sd_b = 0f32.max(m[4] / w - mean_b * mean_b).sqrt();
    for i in 0..n {
        let za = if sd_a > 0.0 {
            (moving[i] - a0 - mean_a) / sd_a
        } else {
            0.0
        };
        let zb = if sd_b > 0.0 {
            (data[target_at + i] - b0 - mean_b) / sd_b
        } else {
            0.0
        };
        out[residual_at + i] = if data[weight_at + i] > 0.0 {
            za - zb
        } else {
            0.0
        };
    }
    l.add_work(n as u64);
    Ok(())
}
