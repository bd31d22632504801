//! `kernels/similarity.cl` on a device: its kernels, their CPU references (which the simulated
//! backend runs), and a host driver over any [`Backend`] that uploads a DRR and a target,
//! reduces the six moments per work-group and adds the groups on the host in f64.
//!
//! This is the device half of the later `Similarity` graph node (see the design note in the
//! registration report): the node will record the same two launches on the frame's image, so
//! only the moments of each candidate cross to the host. Today's registration scores on the
//! host (`metric.rs`); the tests here hold the kernels to those references.

use drr_engine::backend::{DeviceArg, DeviceOp};
use drr_engine::{
    Backend, BackendError, CpuLaunch, DeviceId, KernelDef, Lane, MemDesc, ProgramSource,
};

pub static SIMILARITY_CL: ProgramSource = ProgramSource {
    file: "similarity.cl",
    text: include_str!("../../kernels/similarity.cl"),
};
pub static MOMENTS: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "moments",
    cpu: moments_cpu,
};
pub static SOBEL: KernelDef = KernelDef {
    program: &SIMILARITY_CL,
    entry: "sobel",
    cpu: sobel_cpu,
};

/// Work-group size of `moments` (its `WG` define).
pub const WG: usize = 128;
/// Pixels each work-item takes, about: sets the number of groups.
const PIXELS_PER_ITEM: usize = 4;

/// The six weighted sums over the pixels, with a = moving - a0 and b = target - b0.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Moments {
    pub w: f64,
    pub a: f64,
    pub b: f64,
    pub aa: f64,
    pub bb: f64,
    pub ab: f64,
}

impl Moments {
    /// Adds the work-groups' partial sums (6 floats each) in f64.
    pub fn from_partials(partials: &[f32]) -> Moments {
        let mut s = [0f64; 6];
        for group in partials.chunks_exact(6) {
            for k in 0..6 {
                s[k] += group[k] as f64;
            }
        }
        Moments {
            w: s[0],
            a: s[1],
            b: s[2],
            aa: s[3],
            bb: s[4],
            ab: s[5],
        }
    }

    /// The weighted NCC (shift-invariant); None when either image is constant.
    pub fn ncc(&self) -> Option<f64> {
        if self.w <= 0.0 {
            return None;
        }
        let cov = self.ab - self.a * self.b / self.w;
        let va = self.aa - self.a * self.a / self.w;
        let vb = self.bb - self.b * self.b / self.w;
        (va > 0.0 && vb > 0.0).then(|| (cov / (va * vb).sqrt()).clamp(-1.0, 1.0))
    }
}

fn defined_wg(l: &CpuLaunch<'_>) -> Result<usize, String> {
    let wg: usize = l
        .define_or("WG", "128")
        .parse()
        .map_err(|e| format!("WG: {e}"))?;
    if wg == 0 || l.global[0] % wg != 0 {
        return Err(format!(
            "global size {} is not a multiple of WG {wg}",
            l.global[0]
        ));
    }
    Ok(wg)
}

/// CPU reference of `moments`: the same pixels per group (grid-stride), summed in f64.
fn moments_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let wg = defined_wg(l)?;
    let (n, a0, b0) = (l.u32(3)? as usize, l.f32(4)?, l.f32(5)?);
    let stride = l.global[0];
    let moving = l.take_f32(0)?;
    let target = l.take_f32(1)?;
    let weight = l.take_f32(2)?;
    let partials = l.take_f32(6)?;
    let groups = stride / wg;
    if partials.len() < groups * 6 || moving.len() < n || target.len() < n || weight.len() < n {
        return Err("moments: a buffer is smaller than its launch".into());
    }
    for g in 0..groups {
        let mut s = [0f64; 6];
        for lid in 0..wg {
            let mut i = g * wg + lid;
            while i < n {
                let (w, a, b) = (
                    weight[i] as f64,
                    (moving[i] - a0) as f64,
                    (target[i] - b0) as f64,
                );
                let m = [w, w * a, w * b, w * a * a, w * b * b, w * a * b];
                for k in 0..6 {
                    s[k] += m[k];
                }
                i += stride;
            }
        }
        for k in 0..6 {
            partials[g * 6 + k] = s[k] as f32;
        }
    }
    l.add_work(n as u64);
    Ok(())
}

/// CPU reference of `sobel` (the order of additions of `metric::sobel`, in f32).
fn sobel_cpu(l: &mut CpuLaunch<'_>) -> Result<(), String> {
    let (rows, cols) = (l.u32(1)? as usize, l.u32(2)? as usize);
    let image = l.take_f32(0)?;
    let gx = l.take_f32(3)?;
    let gy = l.take_f32(4)?;
    let n = rows * cols;
    if image.len() < n || gx.len() < n || gy.len() < n {
        return Err("sobel: a buffer is smaller than the image".into());
    }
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

fn upload<B: Backend>(
    backend: &B,
    device: DeviceId,
    data: &[f32],
    label: &str,
) -> Result<(B::Mem, B::Event), BackendError> {
    let desc = MemDesc::buffer_f32(data.len().max(1));
    let mem = backend.alloc(device, &desc, label)?;
    // SAFETY: `data` outlives the event: every caller waits on it before returning.
    let ev = unsafe {
        backend.enqueue(
            device,
            Lane::Compute(0),
            DeviceOp::Upload {
                dst: &mem,
                dst_desc: desc,
                src: data.as_ptr().cast(),
                len: std::mem::size_of_val(data),
            },
            &[],
        )?
    };
    Ok((mem, ev))
}

fn download<B: Backend>(
    backend: &B,
    device: DeviceId,
    mem: &B::Mem,
    out: &mut [f32],
    after: &[B::Event],
) -> Result<(), BackendError> {
    // SAFETY: `out` is borrowed until the wait below returns.
    let ev = unsafe {
        backend.enqueue(
            device,
            Lane::Compute(0),
            DeviceOp::Download {
                src: mem,
                dst: out.as_mut_ptr().cast(),
                len: std::mem::size_of_val(out),
            },
            after,
        )?
    };
    backend.flush(device, Lane::Compute(0))?;
    backend.wait(&[ev])
}

/// The moments of `moving` against `target` under `weight` on `device`, and the groups'
/// partial sums as the device left them.
pub fn moments_on<B: Backend>(
    backend: &B,
    device: DeviceId,
    moving: &[f32],
    target: &[f32],
    weight: &[f32],
    (a0, b0): (f32, f32),
) -> Result<(Moments, Vec<f32>), BackendError> {
    let n = moving.len();
    if target.len() != n || weight.len() != n || n == 0 {
        return Err(BackendError::Other(format!(
            "moments: {n} moving, {} target and {} weight values",
            target.len(),
            weight.len()
        )));
    }
    let groups = n.div_ceil(WG * PIXELS_PER_ITEM).clamp(1, 1024);
    let (m, e0) = upload(backend, device, moving, "similarity.moving")?;
    let (t, e1) = upload(backend, device, target, "similarity.target")?;
    let (w, e2) = upload(backend, device, weight, "similarity.weight")?;
    let out_desc = MemDesc::buffer_f32(groups * 6);
    let out = backend.alloc(device, &out_desc, "similarity.partials")?;
    let defines = [("WG", WG.to_string())];
    // SAFETY: no host pointers in a launch.
    let launch = unsafe {
        backend.enqueue(
            device,
            Lane::Compute(0),
            DeviceOp::Launch {
                kernel: &MOMENTS,
                defines: &defines,
                args: vec![
                    DeviceArg::Mem(&m, MemDesc::buffer_f32(n)),
                    DeviceArg::Mem(&t, MemDesc::buffer_f32(n)),
                    DeviceArg::Mem(&w, MemDesc::buffer_f32(n)),
                    DeviceArg::U32(n as u32),
                    DeviceArg::F32(a0),
                    DeviceArg::F32(b0),
                    DeviceArg::Mem(&out, out_desc),
                ],
                global: [groups * WG, 1, 1],
                local: Some([WG, 1, 1]),
            },
            &[e0, e1, e2],
        )?
    };
    let mut partials = vec![0f32; groups * 6];
    download(backend, device, &out, &mut partials, &[launch])?;
    Ok((Moments::from_partials(&partials), partials))
}

/// The Sobel gradients (x, y) of a `rows` x `cols` image on `device`.
pub fn sobel_on<B: Backend>(
    backend: &B,
    device: DeviceId,
    image: &[f32],
    rows: usize,
    cols: usize,
) -> Result<(Vec<f32>, Vec<f32>), BackendError> {
    let n = rows * cols;
    if image.len() != n || n == 0 {
        return Err(BackendError::Other(format!(
            "sobel: {} values for {rows}x{cols} pixels",
            image.len()
        )));
    }
    let desc = MemDesc::buffer_f32(n);
    let (src, e0) = upload(backend, device, image, "similarity.image")?;
    let gx = backend.alloc(device, &desc, "similarity.gx")?;
    let gy = backend.alloc(device, &desc, "similarity.gy")?;
    // SAFETY: no host pointers in a launch.
    let launch = unsafe {
        backend.enqueue(
            device,
            Lane::Compute(0),
            DeviceOp::Launch {
                kernel: &SOBEL,
                defines: &[],
                args: vec![
                    DeviceArg::Mem(&src, desc),
                    DeviceArg::U32(rows as u32),
                    DeviceArg::U32(cols as u32),
                    DeviceArg::Mem(&gx, desc),
                    DeviceArg::Mem(&gy, desc),
                ],
                global: [cols, rows, 1],
                local: None,
            },
            &[e0],
        )?
    };
    let (mut x, mut y) = (vec![0f32; n], vec![0f32; n]);
    download(backend, device, &gx, &mut x, std::slice::from_ref(&launch))?;
    download(backend, device, &gy, &mut y, &[launch])?;
    Ok((x, y))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::backend::opencl::OpenClBackend;
    use crate::engine::backend::sim::{SimBackend, SimDevice};
    use crate::register::metric::{self, Metric, Prepared};

    // Not multiples of the work-group: the grid-stride tails are exercised.
    const R: usize = 61;
    const C: usize = 67;

    fn images() -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let target: Vec<f32> = (0..R * C)
            .map(|i| {
                let (r, c) = ((i / C) as f32, (i % C) as f32);
                // A DRR-like level (line integrals of a few units) with structure.
                3.0 + (r * 0.21).sin() * (c * 0.13).cos()
                    + if (c - 20.0).abs() < 4.0 { 1.5 } else { 0.0 }
            })
            .collect();
        let moving: Vec<f32> = target
            .iter()
            .enumerate()
            .map(|(i, v)| 0.8 * v + 0.3 * ((i % 13) as f32 / 13.0) + 1.0)
            .collect();
        let weight: Vec<f32> = (0..R * C)
            .map(|i| {
                if i % C < 5 || (i / C) > R - 4 {
                    0.0
                } else {
                    1.0
                }
            })
            .collect();
        (moving, target, weight)
    }

    fn f64s(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&x| x as f64).collect()
    }

    /// The checks every backend must pass; returns the partial sums for comparing backends.
    fn conformance<B: Backend>(backend: &B, tolerance: f64) -> Vec<f32> {
        let d = DeviceId(0);
        let (moving, target, weight) = images();
        let want = metric::ncc(&f64s(&moving), &f64s(&target), &f64s(&weight)).unwrap();
        // The shifts: the target's mean, and a rough guess of the DRR's (its first pixel).
        let (m, partials) =
            moments_on(backend, d, &moving, &target, &weight, (moving[0], 3.0)).unwrap();
        let got = m.ncc().unwrap();
        assert!((got - want).abs() < tolerance, "NCC {got} vs {want}");
        assert_eq!(m.w, weight.iter().map(|&w| w as f64).sum::<f64>());
        // Gradient NCC: the device's Sobel images, correlated under the eroded weights.
        let (gx, gy) = sobel_on(backend, d, &moving, R, C).unwrap();
        let (hx, hy) = metric::sobel(&f64s(&moving), R, C);
        let scale = hx.iter().chain(&hy).fold(0f64, |a, v| a.max(v.abs()));
        for (a, b) in gx.iter().chain(&gy).zip(hx.iter().chain(&hy)) {
            assert!((*a as f64 - b).abs() <= 1e-6 * scale, "{a} vs {b}");
        }
        let (tx, ty) = sobel_on(backend, d, &target, R, C).unwrap();
        let eroded: Vec<f32> = metric::erode3(&f64s(&weight), R, C)
            .iter()
            .map(|&w| w as f32)
            .collect();
        let x = moments_on(backend, d, &gx, &tx, &eroded, (0.0, 0.0))
            .unwrap()
            .0;
        let y = moments_on(backend, d, &gy, &ty, &eroded, (0.0, 0.0))
            .unwrap()
            .0;
        let grad = 0.5 * (x.ncc().unwrap() + y.ncc().unwrap());
        let host = Prepared::new(Metric::GradNcc, &target, R, C, Some(&weight))
            .unwrap()
            .score(&moving)
            .unwrap();
        assert!(
            (grad - host).abs() < tolerance,
            "gradient NCC {grad} vs {host}"
        );
        partials
    }

    #[test]
    fn similarity_kernels_match_the_host_metrics_on_the_simulated_backend() {
        let sim = SimBackend::new(vec![SimDevice::cpu("sim0")]);
        // The CPU reference sums each group in f64; the f32 store of the partial sums and the
        // raw-moment formula leave 1e-8 (measured).
        conformance(&sim, 1e-7);
        let short = moments_on(
            &sim,
            DeviceId(0),
            &[1.0, 2.0],
            &[1.0],
            &[1.0, 1.0],
            (0.0, 0.0),
        );
        assert!(
            short
                .unwrap_err()
                .to_string()
                .contains("2 moving, 1 target")
        );
    }

    #[test]
    fn similarity_kernels_on_opencl_match_their_cpu_reference() {
        let backend = match OpenClBackend::open(&|d| d.id.0 == 0) {
            Ok(b) => b,
            Err(e) if std::env::var("DRR_SKIP_OPENCL").as_deref() == Ok("1") => {
                eprintln!("skipped (DRR_SKIP_OPENCL=1): {e}");
                return;
            }
            Err(e) => panic!("no OpenCL device ({e}); set DRR_SKIP_OPENCL=1 to skip"),
        };
        // The device sums in f32 (about 4 pixels per item, then a tree of 128 per group): with
        // the shifts, NCC and gradient NCC agree with the host's f64 to 1e-8 on PoCL
        // (measured); 1e-6 leaves room for other devices' summation orders.
        let device = conformance(&backend, 1e-6);
        let sim = SimBackend::new(vec![SimDevice::cpu("sim0")]);
        let reference = conformance(&sim, 1e-7);
        assert_eq!(device.len(), reference.len());
        for (k, (a, b)) in device.iter().zip(&reference).enumerate() {
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                "partial {k}: {a} vs {b}"
            );
        }
    }
}
