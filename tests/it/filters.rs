//! Filters: pre-filters on bricks against the filter on the whole volume and against a float64
//! reference, downsampling as a speed mode, per-tile blur against the composite's blur
//! (linearity), global filters against their formulas, OpenCL against the CPU mirrors, and
//! parameter checks.

use crate::common::*;

use std::sync::Arc;

use drr::engine::{Backend, Executor};
use drr::{Image, Projection, Renderer, Volume};

const EPS: f32 = f32::EPSILON;

fn speckled() -> Arc<Volume> {
    crate::common::speckled([24, 20, 18], [1.1, 0.9, 1.3], [-12.0, -8.5, -11.0])
}

fn views(dim: [usize; 2], size_mm: [f64; 2]) -> Vec<Projection> {
    cone_views(&[20.0, 90.0, 211.0], dim, size_mm)
}

/// A graph: Decompose, optional pre-filter ops, a trilinear march, optional post-filter ops,
/// the composite and optional global ops.
fn graph(split: &str, pre: &str, post: &str, global: &str) -> String {
    let mut nodes = vec![
        format!(r#""split": Decompose({split})"#),
        r#""march": RayMarch(model: Trilinear, step_voxels: 0.5, sampler: Buffer)"#.into(),
        r#""sum": Composite()"#.into(),
    ];
    let mut chain = vec!["split"];
    if !pre.is_empty() {
        nodes.push(format!(r#""pre": PreFilter(ops: [{pre}])"#));
        chain.push("pre");
    }
    chain.push("march");
    if !post.is_empty() {
        nodes.push(format!(r#""post": PostFilter(ops: [{post}])"#));
        chain.push("post");
    }
    chain.push("sum");
    if !global.is_empty() {
        nodes.push(format!(r#""film": GlobalFilter(ops: [{global}])"#));
        chain.push("film");
    }
    let edges: Vec<String> = chain
        .windows(2)
        .map(|w| format!(r#"("{}", "{}")"#, w[0], w[1]))
        .collect();
    format!(
        "(version: 1, nodes: {{ {} }}, edges: [{}])",
        nodes.join(", "),
        edges.join(", ")
    )
}

fn renderer<B: Backend>(
    exec: &Executor<B>,
    g: &str,
    vol: &Arc<Volume>,
    dim: [usize; 2],
) -> Renderer<B> {
    let g = Arc::new(drr::parse_graph("test", g).unwrap_or_else(|e| panic!("{e}\n{g}")));
    Renderer::new(exec, g, vol.clone(), dim).unwrap_or_else(|e| panic!("{e}"))
}

fn renders<B: Backend>(
    exec: &Executor<B>,
    g: &str,
    vol: &Arc<Volume>,
    ps: &[Projection],
) -> Vec<Image> {
    let mut r = renderer(exec, g, vol, [ps[0].rows, ps[0].cols]);
    ps.iter().map(|p| r.render(p).unwrap()).collect()
}

fn assert_close(a: &Image, b: &Image, tol: f32, what: &str) {
    let d = max_abs_diff(a, b);
    assert!(
        d <= tol,
        "{what}: max difference {d} > {tol} (max {})",
        a.max()
    );
}

const CHAINS: &[&str] = &[
    "Gaussian(sigma_voxels: 1.0)",
    "Threshold(below: 0.02)",
    "Downsample(factor: 2)",
    "Clamp(low: 0.012, high: 0.028), Gaussian(sigma_voxels: 1.4)",
    "Gaussian(sigma_voxels: 0.8), Downsample(factor: 2), Threshold(below: 0.018)",
    "Downsample(factor: 2), Gaussian(sigma_voxels: 0.7), GainOffset(gain: 2.0, offset: 0.0)",
];

/// Bricks store the halo each chain needs (Gaussian radius, times the downsampling factor), so
/// every voxel a brick's march reads is filtered from the same voxels, with the same float
/// operations, as on the unsplit volume: bit for bit. What is left is the march's summation
/// order, as in tests/it/decomposition.rs: within (n + 2) ulp of the image maximum for n bricks;
/// we allow 4 n ulp.
#[test]
fn pre_filters_on_bricks_match_the_whole_volume() {
    let exec = sim(1);
    let vol = speckled();
    let ps = views([30, 36], [60.0, 72.0]);
    for pre in CHAINS {
        for axis in ["X", "Y", "Z", "Auto"] {
            let g = |n: usize| {
                graph(
                    &format!("bricks_per_device: {n}, axis: {axis}"),
                    pre,
                    "",
                    "",
                )
            };
            let one = renders(&exec, &g(1), &vol, &ps);
            assert!(one[0].max() > 0.1, "{pre}: the view must see the volume");
            for n in [2, 3, 5] {
                for (a, b) in one.iter().zip(renders(&exec, &g(n), &vol, &ps)) {
                    let tol = 4.0 * n as f32 * EPS * a.max();
                    assert_close(a, &b, tol, &format!("{pre}, axis {axis}, {n} bricks"));
                }
            }
        }
    }
}

/// Zero-padded separable Gaussian in f64, truncated at ceil(3 sigma), normalised weights.
fn gaussian_f64(dims: [usize; 3], v: &[f64], sigma: f64) -> Vec<f64> {
    let r = (3.0 * sigma).ceil() as i64;
    let w: Vec<f64> = (-r..=r)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = w.iter().sum();
    let w: Vec<f64> = w.iter().map(|x| x / sum).collect();
    let idx = |p: [usize; 3]| p[0] + dims[0] * (p[1] + dims[1] * p[2]);
    let mut cur = v.to_vec();
    for axis in 0..3 {
        let mut next = vec![0.0; cur.len()];
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let p = [x, y, z];
                    let mut acc = 0.0;
                    for k in -r..=r {
                        let q = p[axis] as i64 + k;
                        if q < 0 || q >= dims[axis] as i64 {
                            continue;
                        }
                        let mut pq = p;
                        pq[axis] = q as usize;
                        acc += w[(k + r) as usize] * cur[idx(pq)];
                    }
                    next[idx(p)] = acc;
                }
            }
        }
        cur = next;
    }
    cur
}

/// Box average of f^3 voxels in f64 onto the coarse grid, outside the volume counting as 0.
fn downsample_f64(dims: [usize; 3], v: &[f64], f: usize) -> ([usize; 3], Vec<f64>) {
    let cd = dims.map(|d| d.div_ceil(f));
    let mut out = vec![0.0; cd.iter().product()];
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let c = x / f + cd[0] * (y / f + cd[1] * (z / f));
                out[c] += v[x + dims[0] * (y + dims[1] * z)];
            }
        }
    }
    out.iter_mut().for_each(|x| *x /= (f * f * f) as f64);
    (cd, out)
}

fn volume_on(grid: drr::volume::Grid, data: Vec<f64>) -> Arc<Volume> {
    Arc::new(
        Volume::new(
            grid.dims,
            grid.spacing_mm,
            grid.origin_mm,
            grid.direction,
            drr::Units::MuPerMm,
            data.iter().map(|&x| x as f32).collect(),
        )
        .unwrap(),
    )
}

/// Against a float64 reference. A Gaussian pass rounds its 2r + 1 weighted terms and sums (and
/// the weights once each): with every value and weight positive, a voxel is within 2r + 2
/// roundings of its f64 value per pass, relatively, so 3 (2r + 2) = 30 ulp for sigma 1.3
/// (r = 4); a 2x2x2 average rounds 8 times. A line integral of positive voxels keeps their
/// relative error, and the two renders' marches differ by their summation order (within
/// 4 n ulp of the maximum). We allow 64 ulp of the image maximum.
#[test]
fn pre_filters_match_a_float64_reference() {
    let exec = sim(1);
    let vol = speckled();
    let grid = vol.grid();
    let ps = views([30, 36], [60.0, 72.0]);
    let v: Vec<f64> = vol.data.iter().map(|&x| x as f64).collect();
    let smooth = gaussian_f64(vol.dims, &v, 1.3);
    let (_, coarse) = downsample_f64(vol.dims, &v, 2);
    let (_, smooth_coarse) = downsample_f64(vol.dims, &smooth, 2);
    let cases = [
        ("Gaussian(sigma_voxels: 1.3)", volume_on(grid, smooth)),
        (
            "Downsample(factor: 2)",
            volume_on(grid.coarsened(2), coarse),
        ),
        (
            "Gaussian(sigma_voxels: 1.3), Downsample(factor: 2)",
            volume_on(grid.coarsened(2), smooth_coarse),
        ),
    ];
    for (pre, reference) in &cases {
        let want = renders(&exec, &graph("", "", "", ""), reference, &ps);
        for n in [1, 3] {
            let got = renders(
                &exec,
                &graph(&format!("bricks_per_device: {n}"), pre, "", ""),
                &vol,
                &ps,
            );
            for (a, b) in want.iter().zip(&got) {
                assert_close(a, b, 64.0 * EPS * a.max(), &format!("{pre}, {n} bricks"));
            }
        }
    }
}

/// A smooth blob (a Gaussian of sigma 6 voxels, 1% of its peak at the faces): downsampling by
/// 2 and trilinear sampling on the coarse grid smooth it. To leading order the box average
/// errs by h^2 f''/24 and linear interpolation by up to h^2 f''/8 per axis across the ray (along
/// it the errors integrate out), with h = 2 voxels and f''/f = 1/sigma^2 at the peak: at most
/// 2 (1/24 + 1/8) h^2/sigma^2 = 3.7% of the peak. We allow 5%, while the march reads an eighth
/// of the voxels.
#[test]
fn downsampling_a_smooth_volume_is_a_close_speed_mode() {
    let exec = sim(1);
    let vol = volume(
        [36, 34, 32],
        [1.0, 1.0, 1.0],
        [-17.5, -16.5, -15.5],
        |x, y, z| {
            let d2 = [(x, 17.5), (y, 16.5), (z, 15.5)]
                .iter()
                .map(|&(i, c)| (i as f32 - c).powi(2))
                .sum::<f32>();
            0.05 * (-d2 / (2.0 * 36.0)).exp()
        },
    );
    let ps = views([30, 30], [80.0, 80.0]);
    let full = renders(&exec, &graph("bricks_per_device: 2", "", "", ""), &vol, &ps);
    let g = graph("bricks_per_device: 2", "Downsample(factor: 2)", "", "");
    let mut r = renderer(&exec, &g, &vol, [30, 30]);
    for (p, f) in ps.iter().zip(&full) {
        let c = r.render(p).unwrap();
        assert_close(f, &c, 0.05 * f.max(), "downsampled by 2");
    }
    // The march sees coarse bricks on the coarse grid, stored in smaller buffers.
    let plan = r.plan();
    let mut seen = 0;
    for inst in plan
        .instances
        .iter()
        .filter(|i| i.label.starts_with("march["))
    {
        let part = inst
            .revised_part
            .as_ref()
            .expect("the brick revised onto the coarse grid");
        let bp = &part.0;
        let fine = &plan.parts[inst.part.unwrap()].info;
        assert_eq!(bp.grid.dims, [18, 17, 16]);
        assert_eq!(bp.grid.spacing_mm, [2.0, 2.0, 2.0]);
        assert!(bp.brick.stored_voxels() * 6 < fine.brick.stored_voxels());
        let brick = &plan.resources[inst.inputs[0][0].0];
        assert_eq!(
            brick.desc.bytes(),
            bp.brick.stored_voxels() * 4,
            "{}",
            brick.label
        );
        seen += 1;
    }
    assert_eq!(seen, 2);
}

/// Blurring is linear: each tile blurred over its rectangle grown by the radius (zero outside
/// it) and then added gives the blur of the sum. Only the grouping of the float sums differs
/// (tiles blurred then added, against added then blurred): positive weights summing to at most
/// 1, so each way is within a few ulp of the image maximum of the exact blur; we allow 16 ulp.
/// The object overfills the detector so grown rectangles are clamped at its edges.
#[test]
fn post_filter_blur_per_tile_equals_the_blur_of_the_composite() {
    let exec = sim(2);
    let vol = speckled();
    let ps = views([30, 34], [36.0, 40.0]);
    for (split, sigma) in [
        ("bricks_per_device: 3", 1.6),
        ("bricks_per_device: 2, axis: X", 0.7),
    ] {
        let blur = format!("Gaussian2D(sigma_px: {sigma})");
        let tiles = renders(&exec, &graph(split, "", &blur, ""), &vol, &ps);
        let whole = renders(&exec, &graph(split, "", "", &blur), &vol, &ps);
        let plain = renders(&exec, &graph(split, "", "", ""), &vol, &ps);
        for ((t, w), p) in tiles.iter().zip(&whole).zip(&plain) {
            assert_close(
                w,
                t,
                16.0 * EPS * w.max(),
                &format!("{split}, sigma {sigma}"),
            );
            assert!(
                max_abs_diff(w, p) > 1e-3 * p.max(),
                "the blur must change the image"
            );
        }
    }
}

/// A one-slice volume seen by parallel rays along z: with the exact model each pixel is the
/// voxel's mu times the 1 mm slice, within 1e-5.
fn slice_image(
    exec: &Executor<impl Backend>,
    dims: [usize; 2],
    mu: impl Fn(usize, usize) -> f32,
    global: &str,
) -> Image {
    let [nx, ny] = dims;
    let vol = volume([nx, ny, 1], [1.0; 3], [0.0; 3], |x, y, _| mu(x, y));
    let p = parallel(
        [0.0, 0.0, 1.0],
        [(nx as f64 - 1.0) / 2.0, (ny as f64 - 1.0) / 2.0, 5.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        ny,
        nx,
        1.0,
    );
    let g = graph("", "", "", global).replace("Trilinear", "Exact");
    renders(exec, &g, &vol, &[p]).remove(0)
}

fn check_formula(img: &Image, expected: impl Fn(usize, usize) -> f64, tol: f64, what: &str) {
    for r in 0..img.rows {
        for c in 0..img.cols {
            let (v, e) = (img.at(r, c) as f64, expected(r, c));
            assert!(
                (v - e).abs() <= tol,
                "{what}: pixel ({r}, {c}) = {v}, expected {e}"
            );
        }
    }
}

/// The line integrals carry 1e-5 relative error (tests/it/exact.rs), which a window of width 0.4
/// amplifies 2.5 times and gamma 2.2 about 2.2 times; 1e-4 is ample for values in [0, 1].
#[test]
fn global_filters_give_their_formulas() {
    let exec = sim(1);
    let (nx, ny) = (9, 7);
    let ramp = |x: usize, y: usize| 0.1 + 0.8 * (x + nx * y) as f32 / (nx * ny - 1) as f32;
    let x = |r: usize, c: usize| ramp(c, r) as f64;
    let img = |ops: &str| slice_image(&exec, [nx, ny], ramp, ops);
    check_formula(&img(""), x, 1e-5, "the slice");
    check_formula(
        &img("WindowLevel(window: 0.4, level: 0.5)"),
        |r, c| ((x(r, c) - 0.3) / 0.4).clamp(0.0, 1.0),
        1e-4,
        "WindowLevel",
    );
    check_formula(
        &img("Gamma(gamma: 2.2)"),
        |r, c| x(r, c).powf(2.2),
        1e-4,
        "Gamma",
    );
    check_formula(
        &img("GainOffset(gain: 2.0, offset: -0.5), Gamma(gamma: 0.5)"),
        |r, c| (2.0 * x(r, c) - 0.5).clamp(0.0, 1.0).sqrt(),
        1e-4,
        "Gamma after GainOffset (clamped)",
    );
    check_formula(
        &img("Normalise"),
        |r, c| (x(r, c) - 0.1) / 0.8,
        1e-4,
        "Normalise",
    );
    check_formula(&img("Invert"), |r, c| 1.0 - x(r, c), 1e-5, "Invert");
    let flat = slice_image(&exec, [5, 4], |_, _| 0.3, "Normalise");
    check_formula(&flat, |_, _| 0.0, 0.0, "Normalise of a flat image");

    // Gaussian2D of a delta next to the image's edge: the separable kernel itself, truncated
    // at the edge (values outside count as 0; weights are not renormalised).
    let (x0, y0, sigma) = (1usize, 5usize, 1.2f64);
    let delta = slice_image(
        &exec,
        [15, 13],
        |x, y| if (x, y) == (x0, y0) { 1.0 } else { 0.0 },
        "Gaussian2D(sigma_px: 1.2)",
    );
    let r = (3.0 * sigma).ceil() as i64;
    let sum: f64 = (-r..=r)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp())
        .sum();
    let w = |k: i64| {
        if k.abs() > r {
            0.0
        } else {
            (-(k * k) as f64 / (2.0 * sigma * sigma)).exp() / sum
        }
    };
    check_formula(
        &delta,
        |row, col| w(row as i64 - y0 as i64) * w(col as i64 - x0 as i64),
        2e-6,
        "Gaussian2D of a delta",
    );
}

/// Every new kernel on OpenCL against its CPU mirror. The 3D and 2D passes, the downsample and
/// the element-wise kernels use the same f32 operations in the same order with contraction
/// off (and the same host-computed taps), so images agree to the line integrals' few ulp
/// (1e-6 relative, as tests/it/opencl_vs_cpu.rs); pow may differ by the 16 ulp OpenCL allows.
#[test]
fn new_kernels_match_their_cpu_mirrors_on_opencl() {
    let Some(cl) = opencl_one() else { return };
    let cpu = sim(1);
    let vol = speckled();
    let ps = views([30, 36], [60.0, 72.0]);
    // (pre, post, global, sampler, tolerance). PoCL's image sampler interpolates in its own
    // float order (1e-5, as tests/it/opencl_vs_cpu.rs).
    let cases = [
        (
            "Threshold(below: 0.015), Clamp(low: 0.0, high: 0.03), Gaussian(sigma_voxels: 1.1)",
            "Gaussian2D(sigma_px: 1.3)",
            "",
            "Buffer",
            1e-6,
        ),
        (
            "Gaussian(sigma_voxels: 0.6), Downsample(factor: 2), Gaussian(sigma_voxels: 0.9)",
            "",
            "Gaussian2D(sigma_px: 0.8), Normalise",
            "Buffer",
            1e-6,
        ),
        (
            "Downsample(factor: 3)",
            "",
            "WindowLevel(window: 0.5, level: 0.6), Gamma(gamma: 1.7)",
            "Buffer",
            1e-5,
        ),
        ("Downsample(factor: 2)", "", "", "Image", 1e-5),
    ];
    for (pre, post, global, sampler, tol) in cases {
        // The global filter runs on the OpenCL device too.
        let g = graph("bricks_per_device: 3", pre, post, global)
            .replace(
                &format!("GlobalFilter(ops: [{global}])"),
                &format!("GlobalFilter(ops: [{global}], on: Kind(Cpu))"),
            )
            .replace("sampler: Buffer", &format!("sampler: {sampler}"));
        let a = renders(&cl, &g, &vol, &ps);
        let b = renders(&cpu, &g, &vol, &ps);
        for (a, b) in a.iter().zip(&b) {
            let rel = max_abs_diff(a, b) / a.max().abs().max(1e-30);
            assert!(
                rel <= tol,
                "{pre} | {post} | {global} | {sampler}: relative difference {rel}"
            );
        }
    }
}

#[test]
fn bad_parameters_are_reported_with_their_position() {
    let text = r#"(version: 1, nodes: {
    "split": Decompose(),
    "pre": PreFilter(ops: [Gaussian(sigma_voxels: 0.0), Downsample(factor: 17), Clamp(low: 1.0, high: 0.5)]),
    "march": RayMarch(),
    "post": PostFilter(ops: [Gaussian2D(sigma_px: 51.0)]),
    "sum": Composite(),
    "film": GlobalFilter(ops: [Gamma(gamma: -1.0), WindowLevel(window: 0.0, level: 0.5)]),
}, edges: [("split", "pre"), ("pre", "march"), ("march", "post"), ("post", "sum"), ("sum", "film")])"#;
    let e = drr::parse_graph("bad.ron", text)
        .map(|_| ())
        .expect_err("bad parameters")
        .to_string();
    for want in [
        "bad.ron:3:37: pre.sigma_voxels: 0 must be greater than 0 and at most 50",
        "bad.ron:3:68: pre.factor: 17 must be between 1 and 16",
        "bad.ron:3:97: pre.high: 0.5 must not be below low 1",
        "bad.ron:5:41: post.sigma_px: 51 must be greater than 0 and at most 50",
        "bad.ron:7:38: film.gamma: -1 must be greater than 0",
        "bad.ron:7:64: film.window: 0 must be greater than 0",
    ] {
        assert!(e.contains(want), "missing `{want}` in:\n{e}");
    }
    let zero = graph("", "Downsample(factor: 0)", "", "");
    let e = drr::parse_graph("z.ron", &zero)
        .map(|_| ())
        .expect_err("factor 0")
        .to_string();
    assert!(e.contains("pre.factor: 0 must be between 1 and 16"), "{e}");
    let nan = graph("", "", "", "Gamma(gamma: NaN)");
    let e = drr::parse_graph("n.ron", &nan)
        .map(|_| ())
        .expect_err("NaN gamma")
        .to_string();
    assert!(e.contains("film.gamma: NaN must be greater than 0"), "{e}");
    let inf = graph("", "Threshold(below: inf)", "", "");
    let e = drr::parse_graph("i.ron", &inf)
        .map(|_| ())
        .expect_err("infinite threshold")
        .to_string();
    assert!(e.contains("pre.below: inf is not a finite number"), "{e}");
}

/// The halo a Gaussian after a Downsample needs is counted in coarse voxels: in separate
/// PreFilter nodes the split cannot know it, so planning says so instead of rendering seams.
#[test]
fn split_chains_that_need_more_halo_are_refused() {
    let g = r#"(version: 1, nodes: {
        "split": Decompose(bricks_per_device: 2),
        "down": PreFilter(ops: [Downsample(factor: 2)]),
        "blur": PreFilter(ops: [Gaussian(sigma_voxels: 1.0)]),
        "march": RayMarch(),
        "sum": Composite(),
    }, edges: [("split", "down"), ("down", "blur"), ("blur", "march"), ("march", "sum")])"#;
    let g = Arc::new(drr::parse_graph("split.ron", g).unwrap());
    let e = Renderer::new(&sim(1), g, speckled(), [8, 8])
        .map(|_| ())
        .expect_err("refused")
        .to_string();
    assert!(e.contains("in one PreFilter"), "{e}");
}

/// Streamed bricks (a device too small for the volume, so each frame uploads, filters and
/// renders bricks through two slots) filter like resident ones, within 4 n ulp of the maximum.
#[test]
fn streamed_bricks_filter_like_resident_ones() {
    let small = drr::open_simulated(vec![
        drr::engine::backend::sim::SimDevice::cpu("small")
            .memory(160 << 10)
            .context(0),
    ]);
    let vol = speckled();
    let ps = views([12, 14], [60.0, 72.0]);
    for pre in [
        CHAINS[0],
        CHAINS[1],
        CHAINS[2],
        "Downsample(factor: 2), Gaussian(sigma_voxels: 0.3)",
    ] {
        // Decompose budgets bricks and tiles; the filters' work buffers need the rest.
        let g = graph("memory_fraction: 0.21", pre, "", "");
        let want = renders(&sim(1), &g, &vol, &ps);
        let mut r = renderer(&small, &g, &vol, [12, 14]);
        let n = r.plan().parts.len();
        assert!(
            r.plan().stream_slots.is_some() && n > 2,
            "{pre}: {}",
            r.plan()
        );
        for (p, w) in ps.iter().zip(&want) {
            let got = r.render(p).unwrap();
            assert_close(
                w,
                &got,
                4.0 * n as f32 * EPS * w.max(),
                &format!("{pre}, streamed"),
            );
        }
    }
}
