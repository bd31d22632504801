//! CPU mirrors of kernels/composite.cl.

use drr_engine::CpuLaunch;

pub(crate) fn zero_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let n = l.u32(1)? as usize;
    let dst = l.take_f32(0)?;
    let n = n.min(dst.len());
    dst[..n].iter_mut().for_each(|v| *v = 0.0);
    Ok(())
}
pub(crate) fn accumulate_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let rect = l.i32x4(2)?;
    let cols = l.u32(3)? as usize;
    let pixels = l.u32(4)? as usize;
    let views = l.global[2].max(1);
    let image = l.take_f32(0)?;
    let tile = l.take_f32(1)?;
    let (r0, c0, h, w) = (
        rect[0] as usize,
        rect[1] as usize,
        rect[2] as usize,
        rect[3] as usize,
    );
    if (r0 + h) * cols > pixels
        || c0 + w > cols
        || views * pixels > image.len()
        || views * h * w > tile.len()
    {
        return Err(format!(
            "{views} tiles {rect:?} do not fit {views} images of {pixels} pixels, {cols} columns"
        ));
    }
    for v in 0..views {
        let (image, tile) = (&mut image[v * pixels..], &tile[v * h * w..]);
        for r in 0..h {
            let dst = &mut image[(r0 + r) * cols + c0..(r0 + r) * cols + c0 + w];
            for (d, s) in dst.iter_mut().zip(&tile[r * w..r * w + w]) {
                *d += *s;
            }
        }
    }
    Ok(())
}

/// One tile alone: the image is 0 but inside the tile's rectangle, where it is 0 + the tile.
pub(crate) fn place_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let rect = l.i32x4(2)?;
    let cols = l.u32(3)? as usize;
    let pixels = l.u32(4)? as usize;
    let views = l.global[2].max(1);
    let image = l.take_f32(0)?;
    let tile = l.take_f32(1)?;
    if views * pixels > image.len() || cols == 0 {
        return Err(format!(
            "{views} images of {pixels} pixels do not fit {}",
            image.len()
        ));
    }
    let [r0, c0, h, w] = rect.map(|v| v as i64);
    for v in 0..views {
        for (p, d) in image[v * pixels..(v + 1) * pixels].iter_mut().enumerate() {
            let (tr, tc) = ((p / cols) as i64 - r0, (p % cols) as i64 - c0);
            *d = 0.0;
            if (0..h).contains(&tr) && (0..w).contains(&tc) {
                let at = (v as i64 * h + tr) * w + tc;
                *d += *tile
                    .get(at as usize)
                    .ok_or_else(|| format!("tile {rect:?} of view {v} is outside its buffer"))?;
            }
        }
    }
    Ok(())
}
