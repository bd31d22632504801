//! Numerical extremes: rays along the axes, through voxel corners and along the planes between
//! bricks; grazing rays; a source inside the volume; SAD from 1 mm to 1e6 mm and the parallel
//! limit; spacing from 1e-3 to 1e3 mm; HU from -3024 to 30000; rays of thousands of samples;
//! exp underflow and overflow on dense paths; detectors from 1x1 to 8192x8192; volumes of 1x1x1
//! and 1xNx1. Every case runs on the CPU mirrors as a simulated CPU (double accumulator) and a
//! simulated GPU (Kahan-compensated floats), and on the first OpenCL device, for the three ray
//! models, whole and in bricks, against analytic chords or the float64 references of
//! nodes/reference.rs. No NaN or Inf ever reaches an image: `Renderer` refuses a non-finite
//! pixel, so every `Ok` below is finite.
//!
//! Tolerances, by model (v is the largest |value| on the ray, in 1/mm; h the step in mm):
//! - Exact: 1e-5 of each value, or of `v x` the box's smallest extent for shorter ones. The
//!   walk runs in f32 relative to the volume centre, so positions carry about 1e-7 of the
//!   volume's extent; a ray leaving through a face at a shallow angle moves its exit by that
//!   over the slope, which is why short grazing chords are held to the extent (tests/it/exact.rs).
//! - Nearest: the exact path of the piecewise-constant voxels, sampled: each sample reads the
//!   cell holding it, so each jump of the value along the ray (entering and leaving a box) and
//!   each end of the ray inside the volume (a source inside it, a detector through it) costs at
//!   most h/2 x v; plus the exact model's rounding.
//! - Trilinear: the f64 integral of the interpolant (Simpson on each cubic piece, exact),
//!   sampled by the midpoint rule: at most h^2/8 per unit slope jump at each kink, and a constant
//!   box has four kinks per axis crossed, slopes up to 1/voxel: 12 x h^2/8 < 2 h^2 (h in voxels)
//!   x v x spacing; plus h/2 x v per end of the ray inside the volume; plus the rounding.
//! - Rounding of positions: f32 coordinates relative to the volume centre carry a few ulp of
//!   its size, and a ray within that distance of a face may fall on either side; where a ray
//!   grazes a face, that decides a long stretch of its chord. Each pixel may also differ by what
//!   its reference changes when the ray moves 4 ulp of the volume's diagonal along any axis
//!   (none for the rays placed exactly on faces, corners and seams).

use crate::common::*;

use std::sync::{Arc, OnceLock};

use drr::engine::backend::opencl::OpenClBackend;
use drr::engine::backend::sim::SimDevice;
use drr::engine::{Backend, Executor};
use drr::geometry::{ConeBeam, Projection, Source, Vec3, add, normalize, scale, sub};
use drr::vocab::Accumulator;
use drr::{Image, Renderer, Volume, reference};

/// One OpenCL executor for every test of this file: each kernel variant builds once.
fn cl() -> Option<&'static Executor<OpenClBackend>> {
    static CL: OnceLock<Option<Executor<OpenClBackend>>> = OnceLock::new();
    CL.get_or_init(opencl_one).as_ref()
}

fn sim_gpu() -> Executor<drr::engine::backend::sim::SimBackend> {
    drr::open_simulated(vec![SimDevice::gpu("simgpu")])
}

/// Runs `$check(exec, backend name)` on the simulated CPU and GPU and on OpenCL.
macro_rules! on_every_backend {
    ($check:ident) => {{
        $check(&sim(1), "sim cpu");
        $check(&sim_gpu(), "sim gpu");
        if let Some(exec) = cl() {
            $check(exec, "opencl");
        }
    }};
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Model {
    Exact,
    Nearest,
    Trilinear,
}

const MODELS: [Model; 3] = [Model::Exact, Model::Nearest, Model::Trilinear];

impl Model {
    fn name(self) -> &'static str {
        match self {
            Model::Exact => "Exact",
            Model::Nearest => "Nearest",
            Model::Trilinear => "Trilinear",
        }
    }

    /// The model's continuous limit in f64.
    fn reference(self, vol: &Volume, p: &Projection) -> Vec<f64> {
        match self {
            Model::Trilinear => reference::trilinear(vol, p),
            Model::Exact | Model::Nearest => reference::exact(vol, p),
        }
    }
}

/// A march graph: `bricks` bricks split along `axis` ("Auto", "X", ...).
fn graph(model: Model, step_voxels: f32, bricks: usize, axis: &str, sampler: &str) -> String {
    march_graph(model.name(), step_voxels, bricks, sampler)
        .replace("Decompose(", &format!("Decompose(axis: {axis}, "))
}

/// `graph` with every march summing with `acc`.
fn with_accumulator(graph: String, acc: Accumulator) -> String {
    graph.replace("RayMarch(", &format!("RayMarch(accumulator: {acc:?}, "))
}

/// Renders, refusing nothing: a non-finite pixel is an error of the renderer, so it fails here.
fn render_ok<B: Backend>(
    exec: &Executor<B>,
    graph: &str,
    vol: &Arc<Volume>,
    p: &Projection,
    what: &str,
) -> Image {
    let g = Arc::new(drr::parse_graph("extremes", graph).unwrap());
    let mut r = Renderer::new(exec, g, vol.clone(), [p.rows, p.cols])
        .unwrap_or_else(|e| panic!("{what}: {e}"));
    let img = r.render(p).unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        img.data.iter().all(|v| v.is_finite()),
        "{what}: non-finite pixel"
    );
    img
}

/// What a case allows beyond float rounding (see the file's header).
#[derive(Clone, Copy)]
struct Allow {
    /// Largest |value| along any ray, 1/mm.
    v: f64,
    /// Value jumps along a ray (nearest: each costs h/2 x v).
    jumps: f64,
    /// Smallest extent of the object, mm (grazing chords are held to 1e-5 of it).
    extent_mm: f64,
    /// Largest voxel spacing, mm (trilinear kinks are measured in voxels).
    spacing_mm: f64,
    /// Ends of the ray inside the volume (a source inside it, a detector through it): each
    /// cuts the sampled integral, costing up to h/2 x v.
    cuts: f64,
    /// Also allow what the reference changes by when the ray moves this far (mm) along any
    /// axis: the f32 rounding of its position, which decides the chords of grazing rays.
    jitter_mm: f64,
}

impl Allow {
    fn box_of(v: f64, vol: &Volume) -> Allow {
        let ext = (0..3)
            .map(|k| vol.dims[k] as f64 * vol.spacing_mm[k])
            .fold(f64::INFINITY, f64::min);
        let smax = vol.spacing_mm.iter().copied().fold(0.0, f64::max);
        Allow {
            v,
            jumps: 2.0,
            extent_mm: ext,
            spacing_mm: smax,
            cuts: 0.0,
            jitter_mm: rounding_mm(vol),
        }
    }

    fn tolerance(&self, model: Model, step_voxels: f32, min_spacing_mm: f64, expected: f64) -> f64 {
        let rounding = 1e-5 * expected.abs().max(self.v * self.extent_mm);
        let h_mm = step_voxels as f64 * min_spacing_mm;
        let start = self.cuts * 0.5 * h_mm * self.v;
        match model {
            Model::Exact => rounding,
            Model::Nearest => rounding + self.jumps * 0.5 * h_mm * self.v + start,
            Model::Trilinear => {
                let h_vox = h_mm / self.spacing_mm;
                rounding + 2.0 * h_vox * h_vox * self.v * self.spacing_mm + start
            }
        }
    }
}

fn min_spacing(vol: &Volume) -> f64 {
    vol.spacing_mm.iter().copied().fold(f64::INFINITY, f64::min)
}

/// `p` with every ray moved by `by_mm` (world).
fn shifted(p: &Projection, by_mm: Vec3) -> Projection {
    let mut q = *p;
    q.pixel00_in_world = add(p.pixel00_in_world, by_mm);
    if let Source::Point(s) = p.source {
        q.source = Source::Point(add(s, by_mm));
    }
    q
}

/// Per pixel, how much the reference changes when the ray moves `jitter_mm` along a world axis.
fn jitter(
    model: Model,
    vol: &Volume,
    p: &Projection,
    expected: &[f64],
    jitter_mm: f64,
) -> Vec<f64> {
    let mut out = vec![0.0; expected.len()];
    if jitter_mm == 0.0 {
        return out;
    }
    for axis in 0..3 {
        for sign in [-1.0, 1.0] {
            let mut by = [0.0; 3];
            by[axis] = sign * jitter_mm;
            for (o, (m, e)) in out
                .iter_mut()
                .zip(model.reference(vol, &shifted(p, by)).iter().zip(expected))
            {
                *o = o.max((m - e).abs());
            }
        }
    }
    out
}

/// f32 positions relative to the volume centre carry a few ulp of its size: 4 ulp of the
/// diagonal, in mm along each axis. A ray within that of a face may be inside or outside.
fn rounding_mm(vol: &Volume) -> f64 {
    4.0 * f32::EPSILON as f64 * vol.diagonal_mm()
}

/// Every pixel within the model's tolerance of its reference (plus `slack`, per pixel).
#[allow(clippy::too_many_arguments)] // a test helper: the case, its reference and its tolerance
fn assert_matches(
    img: &Image,
    expected: &[f64],
    slack: &[f64],
    model: Model,
    step: f32,
    vol: &Volume,
    allow: &Allow,
    what: &str,
) {
    assert_eq!(img.data.len(), expected.len(), "{what}");
    for (i, (&v, &e)) in img.data.iter().zip(expected).enumerate() {
        let tol = allow.tolerance(model, step, min_spacing(vol), e) + slack[i];
        let err = (v as f64 - e).abs();
        assert!(
            err <= tol,
            "{what}: pixel ({}, {}) = {v}, expected {e} (error {err:.3e} > {tol:.3e})",
            i / img.cols,
            i % img.cols
        );
    }
}

/// The step each model is run at: the exact model ignores it; the sampled ones take small steps
/// so the discretisation bound stays below the features the cases probe.
fn step_of(model: Model) -> f32 {
    match model {
        Model::Exact => 1.0,
        Model::Nearest => 0.02,
        Model::Trilinear => 0.05,
    }
}

/// Renders `p` with every model, whole and in 1..=3 bricks along each axis (the rays along seam
/// planes meet brick boundaries), and checks each against its reference.
fn check_views<B: Backend>(
    exec: &Executor<B>,
    backend: &str,
    vol: &Arc<Volume>,
    views: &[(String, Projection)],
    allow: &Allow,
    splits: &[(usize, &str)],
) {
    for model in MODELS {
        let step = step_of(model);
        for (name, p) in views {
            let expected = model.reference(vol, p);
            let slack = jitter(model, vol, p, &expected, allow.jitter_mm);
            for &(bricks, axis) in splits {
                if bricks > vol.dims[["X", "Y", "Z"].iter().position(|a| *a == axis).unwrap_or(0)] {
                    continue;
                }
                let what = format!(
                    "{backend} {} {name}, {bricks} bricks along {axis}",
                    model.name()
                );
                let img = render_ok(
                    exec,
                    &graph(model, step, bricks, axis, "Buffer"),
                    vol,
                    p,
                    &what,
                );
                assert_matches(&img, &expected, &slack, model, step, vol, allow, &what);
            }
        }
    }
}

const SPLITS: [(usize, &str); 7] = [
    (1, "X"),
    (2, "X"),
    (3, "X"),
    (2, "Y"),
    (3, "Y"),
    (2, "Z"),
    (3, "Z"),
];

/// A volume of constant `value` (1/mm).
fn constant(dims: [usize; 3], spacing_mm: [f64; 3], origin_mm: Vec3, value: f32) -> Arc<Volume> {
    volume(dims, spacing_mm, origin_mm, move |_, _, _| value)
}

/// Parallel rays along `dir` on a lattice of `pitch_mm` centred on the ray through the volume's
/// centre, with the detector beyond the volume (rays end at the detector).
fn parallel_through(
    vol: &Volume,
    dir: Vec3,
    u: Vec3,
    v: Vec3,
    rows: usize,
    cols: usize,
    pitch_mm: f64,
) -> Projection {
    let far = add(
        vol.centre_mm(),
        scale(normalize(dir), vol.diagonal_mm() + 1.0),
    );
    parallel(dir, far, u, v, rows, cols, pitch_mm)
}

// --- Rays along each axis, through voxel corners and along brick boundaries ---------------------

/// A 6x5x4 box of 0.7/mm on a 1 mm grid at the origin: rays on a 0.5 mm lattice through its
/// centre fall on voxel centres, cell faces and cell edges, and on the planes between bricks.
fn axis_views() -> (Arc<Volume>, Vec<(String, Projection)>) {
    let vol = constant([6, 5, 4], [1.0; 3], [0.0; 3], 0.7);
    let (x, y, z) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
    let neg = |a: Vec3| scale(a, -1.0);
    let s = 1.0 / 2f64.sqrt();
    let t = 1.0 / 3f64.sqrt();
    let views = vec![
        ("+x", x, y, neg(z)),
        ("-x", neg(x), neg(y), neg(z)),
        ("+y", y, x, neg(z)),
        ("-y", neg(y), x, z),
        ("+z", z, x, y),
        ("-z", neg(z), x, neg(y)),
        // Through voxel corners: x + 0.5 and y + 0.5 integers at once.
        ("xy diagonal", [s, s, 0.0], [-s, s, 0.0], neg(z)),
        (
            "space diagonal",
            [t; 3],
            [-s, s, 0.0],
            [-0.408248290463863, -0.408248290463863, 0.816496580927726],
        ),
    ];
    let views = views
        .into_iter()
        .map(|(name, dir, u, v)| {
            (
                name.to_string(),
                parallel_through(&vol, dir, u, v, 15, 17, 0.5),
            )
        })
        .collect();
    (vol, views)
}

fn axis_rays_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    let (vol, views) = axis_views();
    // Rays exactly on cell faces, corners and seams: each lies on the side the half-open cells
    // [i - 1/2, i + 1/2) give it, with no allowance for moving it.
    let allow = Allow {
        jitter_mm: 0.0,
        ..Allow::box_of(0.7, &vol)
    };
    for (name, p) in &views {
        assert!(
            reference::exact(&vol, p).contains(&0.0),
            "{name}: some rays must miss"
        );
    }
    check_views(exec, backend, &vol, &views, &allow, &SPLITS);
}

#[test]
fn rays_along_axes_through_corners_and_brick_boundaries() {
    on_every_backend!(axis_rays_on);
}

// --- Grazing rays -------------------------------------------------------------------------------

/// Parallel rays that enter through the x faces of an 8x6x5 box and run at slopes from 1e-2
/// down to 1e-40 (denormal in f32) along its y faces, or exactly in them: each such ray sees a
/// chord between 0 and the whole box, decided by rounding-sized offsets.
fn grazing_views(vol: &Volume) -> Vec<(String, Projection)> {
    let mut out = Vec::new();
    for slope in [1e-2, 1e-4, 1e-7, 1e-20, 1e-40, 0.0] {
        for (axis_name, axis) in [("y", 1), ("z", 2)] {
            let mut dir = [1.0, 0.0, 0.0];
            dir[axis] = slope;
            let dir = normalize(dir);
            // Detector lattice spanned by y and z made orthogonal to the ray, 0.25 mm pitch, so
            // rows and columns hit the faces y = -0.5, 5.5 and z = -0.5, 4.5 (and the halfway
            // planes) at the box centre.
            let u = normalize(sub([0.0, 1.0, 0.0], scale(dir, dir[1])));
            let v = normalize(sub([0.0, 0.0, -1.0], scale(dir, -dir[2])));
            out.push((
                format!("slope {slope:e} in {axis_name}"),
                parallel_through(vol, dir, u, v, 25, 29, 0.25),
            ));
        }
    }
    out
}

fn grazing_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    let vol = constant([8, 6, 5], [1.0; 3], [0.0; 3], 0.3);
    let views = grazing_views(&vol);
    check_views(
        exec,
        backend,
        &vol,
        &views,
        &Allow::box_of(0.3, &vol),
        &[(1, "X"), (3, "Y"), (2, "Z")],
    );
}

#[test]
fn grazing_rays() {
    on_every_backend!(grazing_on);
}

// --- A source inside the volume ---------------------------------------------------------------

/// Wide cone beams whose source sits inside the volume: at its centre, near a corner, on a
/// voxel corner, and on the plane between two bricks. Rays run from the source through the
/// pixel, so each sees the chord from the source to where it leaves the box (the half behind
/// the source is not integrated).
fn inside_views(vol: &Volume) -> Vec<(String, Projection)> {
    let o = vol.origin_mm;
    let s = vol.spacing_mm;
    let at = |i: [f64; 3]| [0, 1, 2].map(|k| o[k] + i[k] * s[k]);
    let sources = [
        ("centre", vol.centre_mm()),
        ("near a corner", at([0.3, 0.2, 6.3])),
        ("on a voxel corner", at([3.5, 2.5, 4.5])),
        // Three bricks along x cut 9 voxels at 3 and 6: the plane x = 2.5 (index) is a seam.
        ("on a brick seam", at([2.5, 3.1, 2.9])),
    ];
    let mut out = Vec::new();
    for (name, src) in sources {
        for (angle, nrm) in [(0.0, None), (120.0, None), (0.0, Some([0.3, -0.5, 0.8]))] {
            let p = ConeBeam {
                sad_mm: 0.0,
                sid_mm: 20.0,
                dim: [19, 21],
                detector_size_mm: [150.0, 160.0],
                isocenter_mm: src,
                gantry_angle_deg: angle,
                nrm,
                ..ConeBeam::default()
            }
            .projection();
            assert_eq!(p.source, Source::Point(src));
            out.push((format!("source {name}, angle {angle}, nrm {nrm:?}"), p));
        }
    }
    out
}

fn inside_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    let vol = constant([9, 8, 7], [1.0, 0.8, 1.2], [-4.0, 2.0, -3.0], 0.5);
    let views = inside_views(&vol);
    for (name, p) in &views {
        let e = reference::exact(&vol, p);
        assert!(
            e.iter().all(|&x| x > 0.0),
            "{name}: every ray starts inside the box"
        );
    }
    let allow = Allow {
        cuts: 1.0,
        jumps: 1.0,
        ..Allow::box_of(0.5, &vol)
    };
    check_views(
        exec,
        backend,
        &vol,
        &views,
        &allow,
        &[(1, "X"), (3, "X"), (2, "Y"), (3, "Z")],
    );
}

#[test]
fn source_inside_the_volume() {
    on_every_backend!(inside_on);
}

// --- SAD from 1 mm to 1e6 mm, and the parallel limit -------------------------------------------

/// Cone beams at SAD 1 mm (the source inside the box) to 1e6 mm, the detector 1.5 SAD from the
/// source and sized to show the whole box and some rays that miss; and the parallel beam they
/// tend to.
fn sad_views(vol: &Volume) -> Vec<(String, Projection)> {
    let diag = vol.diagonal_mm();
    let mut out = Vec::new();
    for sad in [1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6] {
        let sid = 1.5 * sad;
        // Up close the box fills a wide cone: show 63 degrees either side.
        let size = if sad < diag {
            4.0 * sid
        } else {
            1.4 * diag * sid / sad
        };
        for angle in [0.0, 70.0] {
            let view = ConeBeam {
                sad_mm: sad,
                sid_mm: sid,
                dim: [17, 19],
                detector_size_mm: [size, size * 1.1],
                isocenter_mm: vol.centre_mm(),
                gantry_angle_deg: angle,
                vup: [0.0, 0.3, 1.0],
                ..ConeBeam::default()
            };
            view.validate().unwrap();
            out.push((format!("SAD {sad:e}, angle {angle}"), view.projection()));
            if sad == 1e6 {
                // The parallel limit, with the cone's pixel pitch at the isocentre.
                let size = view.detector_size_mm.map(|s| s * sad / sid);
                let par = ConeBeam {
                    parallel: true,
                    detector_size_mm: size,
                    ..view
                };
                out.push((format!("parallel, angle {angle}"), par.projection()));
            }
        }
    }
    out
}

fn sad_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    let vol = constant([10, 9, 8], [1.0; 3], [-4.3, -4.1, -3.2], 0.4);
    let views = sad_views(&vol);
    // The parallel beam is the cone's limit: the same rays, to within their divergence over
    // the box (1e-5 of its size at 1e6 mm), which moves chords by that much.
    for angle in [0.0, 70.0] {
        let get = |n: &str| &views.iter().find(|(name, _)| name == n).unwrap().1;
        let cone = reference::exact(&vol, get(&format!("SAD 1e6, angle {angle}")));
        let par = reference::exact(&vol, get(&format!("parallel, angle {angle}")));
        let d = cone
            .iter()
            .zip(&par)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            d < 1e-4,
            "angle {angle}: cone at 1e6 mm and parallel differ by {d}"
        );
    }
    // At SAD 1 mm both the source and the detector (1.5 mm from it) lie inside the box.
    let allow = Allow {
        cuts: 2.0,
        ..Allow::box_of(0.4, &vol)
    };
    check_views(exec, backend, &vol, &views, &allow, &[(1, "X"), (3, "Y")]);
}

#[test]
fn sad_from_one_millimetre_to_a_kilometre_and_parallel() {
    on_every_backend!(sad_on);
}

// --- Spacing from 1e-3 mm to 1e3 mm -----------------------------------------------------------

/// A 7x6x5 box with `spacing_mm`, offset from the world origin by a fraction of a voxel, and
/// cone beams at 20 box diagonals.
fn scaled_case(spacing_mm: [f64; 3]) -> (Arc<Volume>, Vec<(String, Projection)>) {
    let origin = [0, 1, 2].map(|k| (0.37 - 3.0) * spacing_mm[k]);
    let vol = constant([7, 6, 5], spacing_mm, origin, 0.9);
    let diag = vol.diagonal_mm();
    let views = [(20.0, None), (160.0, None), (0.0, Some([0.5, 0.4, 0.77]))]
        .into_iter()
        .map(|(angle, nrm)| {
            let view = ConeBeam {
                sad_mm: 20.0 * diag,
                sid_mm: 30.0 * diag,
                dim: [17, 19],
                detector_size_mm: [2.0 * diag, 2.2 * diag],
                isocenter_mm: vol.centre_mm(),
                gantry_angle_deg: angle,
                nrm,
                ..ConeBeam::default()
            };
            view.validate().unwrap();
            (
                format!("spacing {spacing_mm:?}, angle {angle}, nrm {nrm:?}"),
                view.projection(),
            )
        })
        .collect();
    (vol, views)
}

fn spacing_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    for s in [1e-3, 0.1, 1.0, 10.0, 1e3] {
        let (vol, views) = scaled_case([s; 3]);
        // Values are 1/mm, so line integrals scale with the spacing: the tolerances are relative
        // to v x extent, and so scale with it too.
        check_views(
            exec,
            backend,
            &vol,
            &views,
            &Allow::box_of(0.9, &vol),
            &[(1, "X"), (3, "Z")],
        );
    }
}

#[test]
fn spacing_from_a_micrometre_to_a_metre() {
    on_every_backend!(spacing_on);
}

/// Spacing 1e-3, 1 and 1e3 mm on the three axes at once. The exact model sees it from oblique
/// cone beams; the sampled models step in units of the smallest spacing (1 um here), so they
/// are shown rays along x only, where a ray takes a few hundred samples rather than millions.
fn anisotropic_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    let (vol, views) = scaled_case([1e-3, 1.0, 1e3]);
    let allow = Allow::box_of(0.9, &vol);
    for (name, p) in &views {
        let expected = reference::exact(&vol, p);
        assert!(
            expected.iter().any(|&e| e > 0.0),
            "{name}: the view must see the volume"
        );
        let slack = jitter(Model::Exact, &vol, p, &expected, allow.jitter_mm);
        for (bricks, axis) in [(1, "X"), (3, "Y"), (2, "Z")] {
            let what = format!("{backend} Exact {name}, {bricks} bricks along {axis}");
            let img = render_ok(
                exec,
                &graph(Model::Exact, 1.0, bricks, axis, "Buffer"),
                &vol,
                p,
                &what,
            );
            assert_matches(
                &img,
                &expected,
                &slack,
                Model::Exact,
                1.0,
                &vol,
                &allow,
                &what,
            );
        }
    }
    let along_x = parallel_through(
        &vol,
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
        9,
        11,
        700.0,
    );
    let views = [("along x".to_string(), along_x)];
    for model in [Model::Nearest, Model::Trilinear] {
        // Trilinear kinks are measured in voxels along the ray: the x spacing.
        let allow = Allow {
            spacing_mm: 1e-3,
            ..allow
        };
        let step = step_of(model);
        let expected = model.reference(&vol, &views[0].1);
        let slack = jitter(model, &vol, &views[0].1, &expected, allow.jitter_mm);
        let what = format!("{backend} {} anisotropic along x", model.name());
        let img = render_ok(
            exec,
            &graph(model, step, 1, "Auto", "Buffer"),
            &vol,
            &views[0].1,
            &what,
        );
        assert_matches(&img, &expected, &slack, model, step, &vol, &allow, &what);
    }
}

#[test]
fn anisotropic_spacing_over_six_decades() {
    on_every_backend!(anisotropic_on);
}

// --- HU from -3024 to 30000 --------------------------------------------------------------------

const MU_WATER: f32 = 0.0194;

/// A graph converting HU (optional), marching, and finishing with Beer-Lambert (optional, on
/// `film_on`: "Host" or a device kind).
fn pipeline(model: Model, step: f32, bricks: usize, hu: bool, beer_on: Option<&str>) -> String {
    let mu = if hu {
        format!(r#""mu": PreFilter(ops: [HuToMu(mu_water_per_mm: {MU_WATER})]),"#)
    } else {
        String::new()
    };
    let film = beer_on.map_or(String::new(), |on| {
        format!(r#""film": GlobalFilter(ops: [BeerLambert], on: {on}),"#)
    });
    let mut edges = vec![];
    let march_in = if hu {
        edges.push(r#"("split", "mu")"#);
        "mu"
    } else {
        "split"
    };
    let e = format!(r#"("{march_in}", "march")"#);
    edges.push(&e);
    edges.push(r#"("march", "sum")"#);
    if beer_on.is_some() {
        edges.push(r#"("sum", "film")"#);
    }
    format!(
        r#"(version: 1, nodes: {{
            "split": Decompose(bricks_per_device: {bricks}),
            {mu}
            "march": RayMarch(model: {}, step_voxels: {step}, sampler: Buffer),
            "sum": Composite(),
            {film}
        }}, edges: [{}])"#,
        model.name(),
        edges.join(", ")
    )
}

const HU_EXTREMES: [f32; 8] = [
    -3024.0, -1024.0, -1000.0, -200.0, 0.0, 1000.0, 3071.0, 30000.0,
];

/// Voxels drawn from the whole HU range, air to dense metal, in no order.
fn hu_volume() -> Arc<Volume> {
    let v = volume(
        [12, 10, 8],
        [0.9, 0.9, 0.9],
        [-5.0, -4.0, -3.0],
        |x, y, z| HU_EXTREMES[(x * 5 + y * 3 + z * 7 + x * y) % HU_EXTREMES.len()],
    );
    Arc::new(Volume {
        units: drr::Units::Hounsfield,
        ..(*v).clone()
    })
}

fn hu_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    let hu = hu_volume();
    let mu = Arc::new(hu.mu_from_hu(MU_WATER));
    let v_max = (MU_WATER * 31.0) as f64;
    let allow = Allow {
        v: v_max,
        ..Allow::box_of(v_max, &mu)
    };
    // Rays along x through voxel centres, one per (y, z) voxel: every model is exact there at
    // a step of half a voxel (nearest takes two samples per cell; the trilinear interpolant is
    // linear between voxel centres, which fall between samples), so all three must give the
    // sum of mu x spacing within the rounding.
    let c = hu.centre_mm();
    let along_x = parallel_through(
        &hu,
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
        8,
        10,
        0.9,
    );
    let expected = reference::exact(&mu, &along_x);
    assert!(
        expected.iter().any(|&e| e > 3.0) && expected.iter().filter(|&&e| e > 0.0).count() > 70
    );
    let no_slack = vec![0.0; expected.len()];
    for model in MODELS {
        for bricks in [1, 3] {
            let what = format!("{backend} {} HU along x, {bricks} bricks", model.name());
            let img = render_ok(
                exec,
                &pipeline(model, 0.5, bricks, true, None),
                &hu,
                &along_x,
                &what,
            );
            assert_matches(
                &img,
                &expected,
                &no_slack,
                Model::Exact,
                1.0,
                &mu,
                &allow,
                &what,
            );
            // exp of the same within the rounding of both.
            let what = format!("{what}, Beer-Lambert");
            let img = render_ok(
                exec,
                &pipeline(model, 0.5, bricks, true, Some("Host")),
                &hu,
                &along_x,
                &what,
            );
            for (v, e) in img.data.iter().zip(&expected) {
                assert!(
                    (*v as f64 - (-e).exp()).abs() <= 1e-6 + 2e-5 * e * (-e).exp(),
                    "{what}: {v} vs exp(-{e})"
                );
            }
        }
    }
    // Oblique cone beams: the exact model against the f64 path through the converted voxels.
    for angle in [15.0, 130.0] {
        let p = ConeBeam {
            sad_mm: 200.0,
            sid_mm: 350.0,
            dim: [15, 17],
            detector_size_mm: [35.0, 40.0],
            gantry_angle_deg: angle,
            isocenter_mm: c,
            vup: [0.1, 0.2, 1.0],
            ..ConeBeam::default()
        }
        .projection();
        let expected = reference::exact(&mu, &p);
        let slack = jitter(Model::Exact, &mu, &p, &expected, allow.jitter_mm);
        let what = format!("{backend} Exact HU, angle {angle}");
        let img = render_ok(
            exec,
            &pipeline(Model::Exact, 1.0, 2, true, None),
            &hu,
            &p,
            &what,
        );
        assert_matches(
            &img,
            &expected,
            &slack,
            Model::Exact,
            1.0,
            &mu,
            &allow,
            &what,
        );
    }
}

#[test]
fn hu_from_minus_3024_to_30000() {
    on_every_backend!(hu_on);
}

// --- Rays of thousands of samples --------------------------------------------------------------

/// A 1 x 8192 x 1 volume and one ray along it through the voxel centres (y is the long axis).
fn long_rod(value: impl Fn(usize) -> f32 + 'static) -> (Arc<Volume>, Projection) {
    let n = 8192;
    let vol = volume(
        [1, n, 1],
        [0.5, 0.25, 0.5],
        [3.0, -1000.0, 7.0],
        move |_, y, _| value(y),
    );
    let p = parallel_through(
        &vol,
        [0.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0],
        1,
        1,
        1.0,
    );
    (vol, p)
}

/// Values from 0.1 to 0.178 in a cycle of seven, with no short binary expansion: a plain f32
/// sum of them drifts.
fn rough(i: usize) -> f32 {
    0.1 + (i % 7) as f32 * 0.013
}

fn long_rays_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    long_rays(exec, backend, Accumulator::Auto);
}

/// As `long_rays_on`, every march summing with `acc`.
fn long_rays<B: Backend>(exec: &Executor<B>, backend: &str, acc: Accumulator) {
    // Nearest, half-voxel steps: two samples in every cell, none on a cell face, so the f64
    // answer is exactly 2 x step x the sum of the voxels, whatever their values. 16384 samples.
    let (vol, p) = long_rod(rough);
    let step_mm = 0.5 * 0.25;
    let sum64: f64 = vol.data.iter().map(|&v| v as f64).sum();
    let expected = 2.0 * step_mm * sum64;
    // What plain f32 accumulation would give: the test's tolerance must be able to tell.
    let naive = vol
        .data
        .iter()
        .flat_map(|&v| [v, v])
        .fold(0f32, |s, v| s + v) as f64
        * step_mm;
    let drift = (naive - expected).abs() / expected;
    assert!(
        drift > 2e-6,
        "a plain f32 sum must drift past the tolerance here: {drift:.2e}"
    );
    for bricks in [1, 3] {
        let what = format!("{backend} Nearest, 16384 samples, {bricks} bricks");
        let v = render_ok(
            exec,
            &with_accumulator(graph(Model::Nearest, 0.5, bricks, "Y", "Buffer"), acc),
            &vol,
            &p,
            &what,
        )
        .at(0, 0) as f64;
        assert!(
            (v - expected).abs() <= 1e-6 * expected,
            "{what}: {v} vs {expected} (relative {:.2e})",
            (v - expected).abs() / expected
        );
    }
    // Constant 0.1/mm: trilinear samples all read exactly f32(0.1) but for the ramps at the
    // ends, whose kinks fall between samples (the midpoint rule is then exact); the exact walk's
    // cell lengths add up to the chord. Both: 0.1 x 8192 x 0.25 mm.
    let (vol, p) = long_rod(|_| 0.1);
    let expected = 0.1f32 as f64 * 8192.0 * 0.25;
    for (model, step) in [(Model::Trilinear, 0.5), (Model::Exact, 1.0)] {
        for bricks in [1, 3] {
            let what = format!(
                "{backend} {} constant, 8192 voxels, {bricks} bricks",
                model.name()
            );
            let v = render_ok(
                exec,
                &with_accumulator(graph(model, step, bricks, "Y", "Buffer"), acc),
                &vol,
                &p,
                &what,
            )
            .at(0, 0) as f64;
            let rel = (v - expected).abs() / expected;
            assert!(
                rel <= 1e-6,
                "{what}: {v} vs {expected} (relative {rel:.2e})"
            );
        }
    }
    // Varying voxels, exact walk: cell lengths carry the rounding of positions up to 4096
    // voxels from the centre, so only 1e-5 (the exact model's tolerance) holds.
    let (vol, p) = long_rod(rough);
    let expected = reference::exact(&vol, &p)[0];
    let what = format!("{backend} Exact rough, 8192 voxels");
    let v = render_ok(
        exec,
        &with_accumulator(graph(Model::Exact, 1.0, 1, "Y", "Buffer"), acc),
        &vol,
        &p,
        &what,
    )
    .at(0, 0) as f64;
    assert!(
        (v - expected).abs() <= 1e-5 * expected,
        "{what}: {v} vs {expected}"
    );
}

#[test]
fn long_rays_keep_float64_accuracy() {
    on_every_backend!(long_rays_on);
}

// --- Dense paths: exp underflow, and line integrals past the largest float ---------------------

/// A 20 mm cube of `mu` (1 mm voxels) and rays along x through voxel centres, where all three
/// models are exact at half-voxel steps (see hu_on): line integrals of 20 mu.
fn dense(mu: f32) -> (Arc<Volume>, Projection) {
    let vol = constant([20, 20, 20], [1.0; 3], [-9.5; 3], mu);
    let p = parallel_through(
        &vol,
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
        3,
        4,
        2.0,
    );
    (vol, p)
}

fn dense_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    dense_with(exec, backend, Accumulator::Auto);
}

/// As `dense_on`, every march summing with `acc`.
fn dense_with<B: Backend>(exec: &Executor<B>, backend: &str, acc: Accumulator) {
    // Optical depths from where exp(-x) leaves the normal floats (87) through the subnormals
    // (to 103.9) to far past them. Float accumulators sum the samples before scaling by the
    // step (here 1/2 mm), so the largest line integral kept finite everywhere is f32::MAX x the
    // step: 1e36/mm x 20 mm = 2e37 (a sum of 4e37) stays clear of it.
    for mu in [4.35f32, 5.0, 5.2, 10.0, 1e3, 1e30, 1e36] {
        let (vol, p) = dense(mu);
        let x = 20.0 * mu as f64;
        for model in MODELS {
            let what = format!("{backend} {} mu {mu:e}", model.name());
            let img = render_ok(
                exec,
                &with_accumulator(pipeline(model, 0.5, 2, false, None), acc),
                &vol,
                &p,
                &what,
            );
            assert!(
                img.data.iter().all(|&v| (v as f64 - x).abs() <= 1e-5 * x),
                "{what}: {:?}, expected {x}",
                img.data
            );
            // Subnormal results are kept to their granularity (1.4e-45), the rest relative.
            for on in ["Host", "Index(0)"] {
                let what = format!("{what}, Beer-Lambert on {on}");
                let img = render_ok(
                    exec,
                    &with_accumulator(pipeline(model, 0.5, 2, false, Some(on)), acc),
                    &vol,
                    &p,
                    &what,
                );
                let want = (-x).exp();
                for &v in &img.data {
                    assert!(
                        v >= 0.0 && (v as f64 - want).abs() <= 2e-5 * x * want + 3e-45,
                        "{what}: {v} vs {want:e}"
                    );
                }
            }
        }
    }
    // 20 mm of 3e37/mm is 6e38, past the largest float (3.4e38): the line integral is refused
    // with the pixel named (inf: a compensated sum that overflows stays inf, never NaN), and the
    // transmitted fraction is 0.
    let (vol, p) = dense(3e37);
    for model in MODELS {
        let what = format!("{backend} {} overflow", model.name());
        let g = Arc::new(
            drr::parse_graph(
                "x",
                &with_accumulator(pipeline(model, 0.5, 1, false, None), acc),
            )
            .unwrap(),
        );
        let err = Renderer::new(exec, g, vol.clone(), [p.rows, p.cols])
            .unwrap()
            .render(&p)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("pixel (0, 0) is inf (not finite)"),
            "{what}: {err}"
        );
        let img = render_ok(
            exec,
            &with_accumulator(pipeline(model, 0.5, 1, false, Some("Host")), acc),
            &vol,
            &p,
            &what,
        );
        assert!(img.data.iter().all(|&v| v == 0.0), "{what}: {:?}", img.data);
    }
}

#[test]
fn dense_paths_underflow_to_zero_and_overflow_is_refused() {
    on_every_backend!(dense_on);
}

// --- Detectors from 1x1 to 8192x8192 -----------------------------------------------------------

/// A 4x3x2 box of 0.5/mm (1 mm voxels, voxel (0,0,0) at the origin) seen by parallel rays along
/// +z on a `rows` x `cols` detector covering x in [-1.1, 4.3] and y in [-0.9, 3.2] mm whatever
/// its size (pixels need not be square), placed beyond the box.
fn detector_view(rows: usize, cols: usize) -> Projection {
    let (x0, x1, y0, y1) = (-1.1, 4.3, -0.9, 3.2);
    let px = (x1 - x0) / cols as f64;
    let py = (y1 - y0) / rows as f64;
    Projection {
        rows,
        cols,
        source: Source::Direction([0.0, 0.0, 1.0]),
        pixel00_in_world: [x0 + px / 2.0, y0 + py / 2.0, 5.0],
        col_step_in_world: [px, 0.0, 0.0],
        row_step_in_world: [0.0, py, 0.0],
    }
}

/// The analytic image of `detector_view`: each ray crosses the whole z extent (2 mm) of 0.5/mm
/// inside the box's footprint, nothing outside. Pixels within `margin` (index units) of the
/// footprint's edge are None (not checked): f32 rounding decides the exact model's side there,
/// and the trilinear interpolant fades out over one voxel beyond the outer voxel centres.
fn detector_expected(p: &Projection, model: Model) -> Vec<Option<f64>> {
    // (inside from, inside to, zero beyond) per axis, index units: where the integral is the
    // full 1.0 and where it is 0.
    let (inner, outer) = match model {
        Model::Trilinear => ([(0.0, 3.0), (0.0, 2.0)], [(-1.0, 4.0), (-1.0, 3.0)]),
        _ => ([(-0.5, 3.5), (-0.5, 2.5)], [(-0.5, 3.5), (-0.5, 2.5)]),
    };
    let margin = 1e-4;
    let mut out = Vec::with_capacity(p.rows * p.cols);
    for r in 0..p.rows {
        for c in 0..p.cols {
            let q = p.pixel_centre(r as f64, c as f64);
            let xy = [q[0], q[1]];
            let inside =
                (0..2).all(|a| xy[a] >= inner[a].0 + margin && xy[a] <= inner[a].1 - margin);
            let outside =
                (0..2).any(|a| xy[a] <= outer[a].0 - margin || xy[a] >= outer[a].1 + margin);
            out.push(if inside {
                Some(1.0)
            } else if outside {
                Some(0.0)
            } else {
                None
            });
        }
    }
    out
}

/// Checks `img` against `detector_expected`: rays along z at half-voxel steps through a
/// constant box are exact in every model (two samples in each cell, none on a face; the
/// trilinear interpolant is linear between the kinks at voxel centres, which fall between
/// samples), so 1e-5 of the chord's integral (1.0) bounds the rounding; 0 must be 0.
fn check_detector(img: &Image, p: &Projection, model: Model, what: &str) {
    assert_eq!((img.rows, img.cols), (p.rows, p.cols), "{what}");
    let expected = detector_expected(p, model);
    let mut checked = 0;
    for (i, (&v, e)) in img.data.iter().zip(&expected).enumerate() {
        if let Some(e) = *e {
            checked += 1;
            let tol = if e == 0.0 { 0.0 } else { 1e-5 };
            assert!(
                (v as f64 - e).abs() <= tol,
                "{what}: pixel ({}, {}) = {v}, expected {e}",
                i / p.cols,
                i % p.cols
            );
        }
    }
    // The trilinear fade leaves about 40% of this detector checked; small ones may see 1 pixel.
    let least = if expected.len() < 100 {
        1
    } else {
        expected.len() / 3
    };
    assert!(checked >= least, "{what}: only {checked} pixels checked");
}

fn detectors_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    let vol = constant([4, 3, 2], [1.0; 3], [0.0; 3], 0.5);
    // 1x1 looks at the box's centre; strips of one row or column are 1 x 8192 and 8192 x 1.
    let sizes = [
        (1, 1),
        (1, 2),
        (2, 1),
        (1, 8192),
        (8192, 1),
        (3, 5),
        (257, 129),
        (640, 480),
    ];
    for (rows, cols) in sizes {
        let p = detector_view(rows, cols);
        for model in MODELS {
            for (bricks, axis) in [(1, "X"), (2, "Z")] {
                let what = format!(
                    "{backend} {} {rows}x{cols}, {bricks} bricks along {axis}",
                    model.name()
                );
                let img = render_ok(
                    exec,
                    &graph(model, 0.5, bricks, axis, "Buffer"),
                    &vol,
                    &p,
                    &what,
                );
                check_detector(&img, &p, model, &what);
            }
        }
        if (rows, cols) == (1, 1) {
            let img = render_ok(
                exec,
                &graph(Model::Exact, 1.0, 1, "X", "Buffer"),
                &vol,
                &p,
                "1x1",
            );
            assert!(
                (img.at(0, 0) as f64 - 1.0).abs() <= 1e-5,
                "{backend} 1x1: {}",
                img.at(0, 0)
            );
        }
    }
}

#[test]
fn detectors_from_one_pixel_to_strips_of_8192() {
    on_every_backend!(detectors_on);
}

/// 8192 x 8192 pixels (64 Mi rays, a 256 MiB image): on OpenCL (PoCL runs it on the CPU's
/// cores) with the exact model, the only path fast enough to keep this file short; the strips
/// above cover the simulated backends at 8192 along each side.
#[test]
fn detector_of_8192_squared_on_opencl() {
    let Some(exec) = cl() else { return };
    let vol = constant([4, 3, 2], [1.0; 3], [0.0; 3], 0.5);
    let p = detector_view(8192, 8192);
    let img = render_ok(
        exec,
        &graph(Model::Exact, 1.0, 2, "X", "Buffer"),
        &vol,
        &p,
        "opencl Exact 8192x8192",
    );
    check_detector(&img, &p, Model::Exact, "opencl Exact 8192x8192");
}

// --- Volumes of 1x1x1 and 1xNx1 -----------------------------------------------------------------

/// Parallel rays along +axis on a 5x5 lattice of `pitch_mm` centred on `centre`, with the
/// detector beyond the volume.
fn along_axis(vol: &Volume, axis: usize, centre: Vec3, pitch_mm: f64) -> Projection {
    let mut dir = [0.0; 3];
    dir[axis] = 1.0;
    let (mut u, mut v) = ([0.0; 3], [0.0; 3]);
    u[(axis + 1) % 3] = 1.0;
    v[(axis + 2) % 3] = 1.0;
    let mut c = centre;
    c[axis] += vol.diagonal_mm() + 1.0;
    parallel(dir, c, u, v, 5, 5, pitch_mm)
}

/// `base` at each (gantry angle, nrm), named after `what` and the turn.
fn turned(base: &ConeBeam, what: &str, turns: &[(f64, Option<Vec3>)]) -> Vec<(String, Projection)> {
    turns
        .iter()
        .map(|&(angle, nrm)| {
            let view = ConeBeam {
                gantry_angle_deg: angle,
                nrm,
                ..base.clone()
            };
            (
                format!("{what} angle {angle} nrm {nrm:?}"),
                view.projection(),
            )
        })
        .collect()
}

fn tiny_volumes_on<B: Backend>(exec: &Executor<B>, backend: &str) {
    // One voxel of 2/mm, 0.5 x 0.7 x 0.9 mm: along each axis the rays through it see 2 x its
    // extent along that axis (the unit impulse), the others nothing. Lattice pitch 0.3 x the
    // smallest cross extent puts the centre ray and its 4-neighbours inside, corners outside.
    let one = constant([1, 1, 1], [0.5, 0.7, 0.9], [1.0, 2.0, 3.0], 2.0);
    let c = one.centre_mm();
    for axis in 0..3 {
        let p = along_axis(&one, axis, c, 0.2);
        let half = [0.25, 0.35, 0.45];
        for model in MODELS {
            let step = step_of(model);
            let what = format!("{backend} {} 1x1x1 along axis {axis}", model.name());
            let img = render_ok(
                exec,
                &graph(model, step, 1, "Auto", "Buffer"),
                &one,
                &p,
                &what,
            );
            for r in 0..5 {
                for col in 0..5 {
                    let q = p.pixel_centre(r as f64, col as f64);
                    let inside = (0..3)
                        .filter(|&k| k != axis)
                        .all(|k| (q[k] - c[k]).abs() < half[k]);
                    let v = img.at(r, col) as f64;
                    if model == Model::Trilinear {
                        // The interpolant of one voxel is a tent: the centre ray integrates its
                        // 1D tent along the axis (2 x spacing); off-centre rays see it scaled by
                        // the tents across, 1 - |offset|/spacing on each cross axis.
                        let w: f64 = (0..3)
                            .filter(|&k| k != axis)
                            .map(|k| (1.0 - (q[k] - c[k]).abs() / one.spacing_mm[k]).max(0.0))
                            .product();
                        let e = 2.0 * one.spacing_mm[axis] * w;
                        // Midpoint rule on a tent of base 2 voxels: exact but at its kink (the
                        // peak), h^2/4 x slope; steps of 0.05 of the smallest spacing.
                        let h_vox = 0.05 * 0.5 / one.spacing_mm[axis];
                        let tol = 1e-5 * 2.0 * one.spacing_mm[axis]
                            + 2.0 * h_vox * h_vox * 2.0 * one.spacing_mm[axis];
                        assert!(
                            (v - e).abs() <= tol,
                            "{what}: ({r}, {col}) = {v}, expected {e}"
                        );
                    } else {
                        let e = if inside {
                            2.0 * one.spacing_mm[axis]
                        } else {
                            0.0
                        };
                        // Nearest: the sampled chord misses at most h/2 at each face.
                        let h = if model == Model::Nearest {
                            step * 0.5
                        } else {
                            0.0
                        };
                        let tol = 1e-5 * 2.0 + 2.0 * (h as f64 / 2.0) * 2.0;
                        assert!(
                            (v - e).abs() <= tol,
                            "{what}: ({r}, {col}) = {v}, expected {e}"
                        );
                    }
                }
            }
        }
    }
    // Oblique views of the single voxel: against its exact chords.
    let base = ConeBeam {
        sad_mm: 50.0,
        sid_mm: 80.0,
        dim: [9, 11],
        detector_size_mm: [3.0, 3.2],
        isocenter_mm: c,
        ..ConeBeam::default()
    };
    let oblique = turned(
        &base,
        "1x1x1",
        &[(30.0, None), (200.0, Some([0.3, 0.9, 0.2]))],
    );
    let lo = [0.75, 1.65, 2.55];
    let hi = [1.25, 2.35, 3.45];
    for (name, p) in &oblique {
        let chords = reference::box_chords(p, &one, lo, hi);
        assert!(
            chords.iter().any(|&x| x > 0.0) && chords.contains(&0.0),
            "{name}"
        );
        let exact = reference::exact(&one, p);
        for (e, ch) in exact.iter().zip(&chords) {
            assert!(
                (e - 2.0 * ch).abs() <= 1e-12,
                "{name}: the reference must give 2 x the chord"
            );
        }
    }
    check_views(
        exec,
        backend,
        &one,
        &oblique,
        &Allow::box_of(2.0, &one),
        &[(1, "X")],
    );

    // A row of 37 voxels along y, 0.3 x 1.2 x 0.4 mm, of 0.1 + 0.01 y: along y the ray through
    // it integrates 1.2 x the sum of its voxels; across it (x, z), each ray sees one voxel.
    let n = 37;
    let row = volume([1, n, 1], [0.3, 1.2, 0.4], [-2.0, 5.0, 0.5], |_, y, _| {
        0.1 + 0.01 * y as f32
    });
    let sum: f64 = row.data.iter().map(|&v| v as f64).sum();
    let c = row.centre_mm();
    let p = along_axis(&row, 1, c, 0.1);
    for model in [Model::Exact, Model::Nearest] {
        for bricks in [1, 3] {
            let what = format!(
                "{backend} {} 1x{n}x1 along y, {bricks} bricks",
                model.name()
            );
            let img = render_ok(
                exec,
                &graph(model, 0.5, bricks, "Y", "Buffer"),
                &row,
                &p,
                &what,
            );
            // The centre ray (2, 2) and those 0.1 mm from it lie inside the 0.3 x 0.4 mm cross
            // section. Nearest steps by half the smallest spacing (0.15 mm), 8 samples in each
            // 1.2 mm cell and none on a face: exact.
            for (r, col) in [(2, 2), (1, 2), (3, 2), (2, 1), (2, 3)] {
                let v = img.at(r, col) as f64;
                assert!(
                    (v - 1.2 * sum).abs() <= 1e-5 * 1.2 * sum,
                    "{what}: ({r}, {col}) = {v} vs {}",
                    1.2 * sum
                );
            }
            assert_eq!(img.at(0, 0), 0.0, "{what}: a corner ray misses");
        }
    }
    for axis in [0, 2] {
        for k in [0, 17, n - 1] {
            let mut centre = c;
            centre[1] = row.origin_mm[1] + k as f64 * 1.2;
            let p = along_axis(&row, axis, centre, 0.05);
            let e = row.spacing_mm[axis] * (0.1 + 0.01 * k as f32) as f64;
            for model in [Model::Exact, Model::Nearest] {
                let what = format!(
                    "{backend} {} 1x{n}x1 across voxel {k} along axis {axis}",
                    model.name()
                );
                let img = render_ok(exec, &graph(model, 0.5, 3, "Y", "Buffer"), &row, &p, &what);
                // Nearest at steps of half the smallest spacing (0.15 mm): the chord of one
                // voxel, sampled, is off by at most a step (h/2 at each face) x its value.
                let tol = if model == Model::Exact {
                    1e-5 * e
                } else {
                    1e-5 * e + 0.15 * e / row.spacing_mm[axis]
                };
                let v = img.at(2, 2) as f64;
                assert!((v - e).abs() <= tol, "{what}: {v} vs {e}");
            }
        }
    }
    // And oblique cone beams through the row, whole and in three bricks, all models.
    let base = ConeBeam {
        sad_mm: 200.0,
        sid_mm: 300.0,
        dim: [7, 31],
        detector_size_mm: [9.0, 70.0],
        isocenter_mm: c,
        ..ConeBeam::default()
    };
    let what = format!("1x{n}x1");
    let views = turned(
        &base,
        &what,
        &[(10.0, None), (95.0, Some([0.2, 0.95, 0.3]))],
    );
    // Values jump by 0.01 between neighbours (of at most 0.46): n such jumps count as
    // n x 0.01 / 0.46 full ones, plus the two ends. Trilinear kinks in the thinnest voxels.
    let v_max = 0.1 + 0.01 * (n - 1) as f64;
    let allow = Allow {
        jumps: 2.0 + n as f64 * 0.01 / v_max,
        spacing_mm: 0.3,
        ..Allow::box_of(v_max, &row)
    };
    check_views(exec, backend, &row, &views, &allow, &[(1, "Y"), (3, "Y")]);
}

#[test]
fn volumes_of_one_voxel_and_one_row() {
    on_every_backend!(tiny_volumes_on);
}

// --- The GPUs' accumulator in the OpenCL kernel --------------------------------------------------

/// PoCL runs march.cl with a double accumulator (a CPU device with fp64); the GPUs' path,
/// Kahan-compensated floats, is tested on it with `RayMarch(accumulator: Kahan)`: long rays
/// within 1e-6 of float64, dense paths to 0 and overflow refused as inf (not NaN).
#[test]
fn kahan_accumulation_in_the_opencl_kernel() {
    let Some(exec) = cl() else { return };
    // The field reaches the kernel: double sums march in SIMD lanes, Kahan's in `march`, and
    // the plan says which was asked for.
    let (vol, p) = dense(1.0);
    for (acc, kernel) in [
        (Accumulator::Auto, "march_lanes"),
        (Accumulator::Kahan, "march"),
    ] {
        let g = with_accumulator(graph(Model::Nearest, 0.5, 1, "Y", "Buffer"), acc);
        let g = Arc::new(drr::parse_graph("kahan", &g).unwrap());
        let mut r = Renderer::new(exec, g, vol.clone(), [p.rows, p.cols]).unwrap();
        let (_, frame) = r.render_frame(&p).unwrap();
        let kernels: Vec<&str> = frame
            .records
            .iter()
            .map(|c| c.what.as_str())
            .filter(|w| w.starts_with("march"))
            .collect();
        assert_eq!(kernels, [kernel], "{acc:?}");
        let noted = r.plan().to_string().contains("(accumulator: Kahan)");
        assert_eq!(noted, acc == Accumulator::Kahan, "{acc:?}:\n{}", r.plan());
    }
    long_rays(exec, "opencl kahan", Accumulator::Kahan);
    dense_with(exec, "opencl kahan", Accumulator::Kahan);
}
