//! CPU mirrors of kernels/smooth.cl, and the Gaussian taps both use.

use drr_engine::CpuLaunch;

/// Radius of a Gaussian truncated at 3 sigma: ceil(3 sigma).
pub fn gaussian_radius(sigma: f32) -> usize {
    (3.0 * sigma as f64).ceil().max(0.0) as usize
}

/// Normalised weights of a Gaussian of `sigma` (in samples), for offsets -radius..=radius.
/// Computed in f64 and rounded once, so every device filters with the same f32 taps.
pub fn gaussian_taps(sigma: f32) -> Vec<f32> {
    let r = gaussian_radius(sigma) as i64;
    let s = sigma as f64;
    let w: Vec<f64> = (-r..=r)
        .map(|k| (-((k * k) as f64) / (2.0 * s * s)).exp())
        .collect();
    let sum: f64 = w.iter().sum();
    w.iter().map(|x| (x / sum) as f32).collect()
}

fn dims3(v: [i32; 4]) -> Result<[usize; 3], String> {
    let d = [v[0], v[1], v[2]];
    if d.iter().any(|&x| x < 0) {
        return Err(format!("negative dims {d:?}"));
    }
    Ok(d.map(|x| x as usize))
}

/// The taps `w[w0 .. w0 + 2 radius + 1]`.
fn taps(w: &[f32], w0: i32, radius: i32) -> Result<&[f32], String> {
    let (w0, r) = (usize::try_from(w0), usize::try_from(radius));
    let (Ok(w0), Ok(r)) = (w0, r) else {
        return Err("negative tap offset or radius".into());
    };
    w.get(w0..w0 + 2 * r + 1)
        .ok_or_else(|| format!("{} weights for taps {w0}..{}", w.len(), w0 + 2 * r + 1))
}

pub(crate) fn gauss3d_pass_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let dv = l.i32x4(2)?;
    let d = dims3(dv)?;
    let axis = dv[3];
    let (w0, radius) = (l.i32(4)?, l.i32(5)?);
    let src = l.take_f32(0)?;
    let dst = l.take_f32(1)?;
    let w = taps(l.take_f32(3)?, w0, radius)?;
    let n: usize = d.iter().product();
    if src.len() < n || dst.len() < n {
        return Err(format!(
            "buffers of {}/{} values for dims {d:?}",
            src.len(),
            dst.len()
        ));
    }
    let (len, stride) = match axis {
        0 => (d[0], 1),
        1 => (d[1], d[0]),
        2 => (d[2], d[0] * d[1]),
        _ => return Err(format!("axis {axis}")),
    };
    let r = radius as i64;
    for z in 0..d[2] {
        for y in 0..d[1] {
            for x in 0..d[0] {
                let p = [x, y, z][axis as usize] as i64;
                let i = x + d[0] * (y + d[1] * z);
                let mut acc = 0f32;
                for k in -r..=r {
                    let q = p + k;
                    if q < 0 || q >= len as i64 {
                        continue;
                    }
                    let j = (i as i64 + k * stride as i64) as usize;
                    acc += w[(k + r) as usize] * src[j];
                }
                dst[i] = acc;
            }
        }
    }
    Ok(())
}

pub(crate) fn downsample3d_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let sv = l.i32x4(2)?;
    let s = dims3(sv)?;
    let f = usize::try_from(sv[3]).map_err(|_| "negative factor".to_string())?;
    let base = dims3(l.i32x4(3)?)?;
    let d = dims3(l.i32x4(4)?)?;
    let src = l.take_f32(0)?;
    let dst = l.take_f32(1)?;
    if src.len() < s.iter().product() || dst.len() < d.iter().product() {
        return Err(format!(
            "buffers of {}/{} values for dims {s:?} -> {d:?}",
            src.len(),
            dst.len()
        ));
    }
    let div = (f * f * f) as f32;
    for cz in 0..d[2] {
        for cy in 0..d[1] {
            for cx in 0..d[0] {
                let mut acc = 0f32;
                'z: for dz in 0..f {
                    let z = base[2] + f * cz + dz;
                    if z >= s[2] {
                        break 'z;
                    }
                    for dy in 0..f {
                        let y = base[1] + f * cy + dy;
                        if y >= s[1] {
                            break;
                        }
                        for dx in 0..f {
                            let x = base[0] + f * cx + dx;
                            if x >= s[0] {
                                break;
                            }
                            acc += src[x + s[0] * (y + s[1] * z)];
                        }
                    }
                }
                dst[cx + d[0] * (cy + d[1] * cz)] = acc / div;
            }
        }
    }
    Ok(())
}

pub(crate) fn gauss2d_pass_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let sr = l.i32x4(2)?;
    let dr = l.i32x4(3)?;
    let t = l.i32x4(5)?;
    let (w0, radius, axis) = (t[0], t[1], t[2]);
    let src = l.take_f32(0)?;
    let dst = l.take_f32(1)?;
    let w = taps(l.take_f32(4)?, w0, radius)?;
    if sr.iter().chain(&dr).any(|&v| v < 0) {
        return Err(format!("negative rectangle {sr:?} or {dr:?}"));
    }
    let (s_rows, s_cols) = (sr[2] as i64, sr[3] as i64);
    let (d_rows, d_cols) = (dr[2] as usize, dr[3] as usize);
    if src.len() < (s_rows * s_cols) as usize || dst.len() < d_rows * d_cols {
        return Err(format!("tile buffers too small for {sr:?} -> {dr:?}"));
    }
    let r = radius as i64;
    for row in 0..d_rows {
        for col in 0..d_cols {
            let (gr, gc) = (dr[0] as i64 + row as i64, dr[1] as i64 + col as i64);
            let mut acc = 0f32;
            for k in -r..=r {
                let s_row = gr - sr[0] as i64 + if axis == 1 { k } else { 0 };
                let s_col = gc - sr[1] as i64 + if axis == 0 { k } else { 0 };
                if s_row < 0 || s_row >= s_rows || s_col < 0 || s_col >= s_cols {
                    continue;
                }
                acc += w[(k + r) as usize] * src[(s_row * s_cols + s_col) as usize];
            }
            dst[row * d_cols + col] = acc;
        }
    }
    Ok(())
}
