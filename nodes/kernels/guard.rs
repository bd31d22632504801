//! CPU mirror of kernels/guard.cl.

use drr_engine::CpuLaunch;

/// The smallest value of each block of 2^shift voxels per side of `vol` (dims x fastest), with
/// the one-voxel apron on the high side: the voxels `occupancy` reads.
pub fn block_min(vol: &[f32], dims: [usize; 3], blocks: [usize; 3], shift: u32) -> Vec<f32> {
    let [nx, ny, nz] = dims;
    let s = 1usize << shift;
    let mut out = vec![f32::INFINITY; blocks.iter().product()];
    for k in 0..blocks[2] {
        for j in 0..blocks[1] {
            for i in 0..blocks[0] {
                let mut m = f32::INFINITY;
                for z in k * s..(k * s + s + 1).min(nz) {
                    for y in j * s..(j * s + s + 1).min(ny) {
                        let row = (z * ny + y) * nx;
                        for &v in &vol[row + i * s..row + (i * s + s + 1).min(nx)] {
                            m = m.min(v);
                        }
                    }
                }
                out[(k * blocks[1] + j) * blocks[0] + i] = m;
            }
        }
    }
    out
}

/// CPU mirror of `block_min` in guard.cl.
pub(crate) fn block_min_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let dims = l.i32x4(1)?.map(|d| d.max(0) as usize);
    let blocks = l.i32x4(3)?;
    let vol: &[f32] = l.take_f32(0)?;
    let out = l.take_f32(2)?;
    let nb = [0, 1, 2].map(|k| blocks[k].max(0) as usize);
    let n: usize = nb.iter().product();
    if vol.len() < dims[0] * dims[1] * dims[2] || out.len() < n {
        return Err("block_min: buffers smaller than their dims".into());
    }
    out[..n].copy_from_slice(&block_min(
        vol,
        [dims[0], dims[1], dims[2]],
        nb,
        blocks[3] as u32,
    ));
    Ok(())
}

/// CPU mirror of `pick` in guard.cl.
pub(crate) fn pick_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let at = l.i32x4(1)?;
    let (plane, planes) = (l.u32(3)? as usize, l.i32(4)?.max(0) as usize);
    let tile: &[f32] = l.take_f32(0)?;
    let out = l.take_f32(2)?;
    if out.len() < 4 {
        return Err("pick: the output holds fewer than 4 values".into());
    }
    for (o, &k) in out.iter_mut().zip(&at) {
        *o = match usize::try_from(k) {
            Ok(k) => {
                let mut v = 0f32;
                for m in 0..planes {
                    v += *tile.get(k + m * plane).ok_or_else(|| {
                        format!("pick: pixel {k} is past the tile's {}", tile.len())
                    })?;
                }
                v
            }
            Err(_) => 0.0,
        };
    }
    Ok(())
}
