//! Sort-last rendering across ranks (nodes/cluster/) without MPI: the ranks are threads
//! joined by `cluster::local_group`, each with simulated devices of its own, and every image is
//! compared with one process holding all of those devices.
//!
//! Tolerances: with one brick per rank the cluster adds the same tiles in the same order as one
//! process, so the images are equal bit for bit; with several bricks on a rank the sums are
//! grouped differently, within 4 n ulp of the image maximum for n bricks (as in
//! tests/it/balancing.rs).

use crate::common::*;

use std::sync::Arc;
use std::time::Duration;

use drr::cluster::{
    ClusterError, ClusterFrame, ClusterRenderer, ClusterSetup, ClusterVolume, Comm, Compositing,
    Fault, FaultKind, LocalTransport, local_group,
};
use drr::engine::Executor;
use drr::engine::backend::sim::{SimBackend, SimDevice};
use drr::io::Region;
use drr::vocab::View;
use drr::{ConeBeam, Image, Renderer, Setup};

fn graph_text(decompose: &str, filters: &str) -> String {
    format!(
        r#"(version: 1, nodes: {{
            "split": Decompose({decompose}),
            "mu": PreFilter(ops: [HuToMu(mu_water_per_mm: 0.0194)]),
            "march": RayMarch(model: Trilinear, step_voxels: 0.7),
            "sum": Composite(),
            "film": GlobalFilter(ops: [{filters}]),
        }}, edges: [("split", "mu"), ("mu", "march"), ("march", "sum"), ("sum", "film")])"#
    )
}

fn graph(decompose: &str, filters: &str) -> Arc<drr::DrrGraph> {
    Arc::new(drr::parse_graph("cluster", &graph_text(decompose, filters)).unwrap())
}

/// A phantom in HU.
fn vol() -> Arc<drr::Volume> {
    Arc::new(drr::phantom::thorax_in([40, 36, 30], [160.0, 150.0, 120.0]))
}

fn views(n: usize) -> Vec<View> {
    (0..n)
        .map(|k| {
            View::new(
                ConeBeam {
                    sad_mm: 400.0,
                    sid_mm: 600.0,
                    dim: [40, 44],
                    detector_size_mm: [300.0, 330.0],
                    gantry_angle_deg: 20.0 + 50.0 * k as f64,
                    ..ConeBeam::default()
                }
                .projection(),
            )
        })
        .collect()
}

/// Device `k` of the whole cluster: speeds 1, 2, 3, ... and memories that differ, so each
/// policy lays the bricks out differently.
fn device(k: usize) -> SimDevice {
    SimDevice::cpu(&format!("sim{k}"))
        .speed(1.0 + k as f64)
        .memory((64 + 32 * k as u64) << 20)
        .context(0)
}

/// One process with the devices of every rank.
fn single(graph: &Arc<drr::DrrGraph>, per_rank: &[usize], views: &[View]) -> (Vec<Image>, usize) {
    let n: usize = per_rank.iter().sum();
    let exec = drr::open_simulated((0..n).map(device).collect());
    let setup = Setup {
        max_detector: [40, 44],
        ..Setup::default()
    };
    let mut r = Renderer::with(&exec, graph.clone(), vol(), setup).unwrap();
    let images = views
        .iter()
        .map(|v| r.render_view_frame(v).unwrap().0)
        .collect();
    (images, r.plan().parts.len())
}

struct Run {
    /// Rank 0's images.
    images: Vec<Image>,
    /// Bricks per rank.
    bricks: Vec<usize>,
    /// Every rank's result.
    results: Vec<Result<(), String>>,
    read: Vec<Option<Region>>,
}

/// What a test does on each rank, with its renderer, after setup.
type Body = dyn Fn(
        usize,
        &mut ClusterRenderer<SimBackend, LocalTransport>,
    ) -> Result<Vec<ClusterFrame>, ClusterError>
    + Sync;

/// Runs ranks as threads: rank r has `per_rank[r]` devices (numbered on from the ranks before).
fn cluster(
    graph: &Arc<drr::DrrGraph>,
    per_rank: &[usize],
    volume: &(dyn Fn() -> ClusterVolume<'static> + Sync),
    setup: &(dyn Fn(usize) -> ClusterSetup<'static> + Sync),
    body: &Body,
) -> Run {
    let group = local_group(per_rank.len());
    let first: Vec<usize> = per_rank
        .iter()
        .scan(0, |a, &n| Some(std::mem::replace(a, *a + n)))
        .collect();
    let outs: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = group
            .into_iter()
            .enumerate()
            .map(|(r, t)| {
                let devices: Vec<SimDevice> =
                    (first[r]..first[r] + per_rank[r]).map(device).collect();
                s.spawn(move || {
                    let exec: Executor<SimBackend> = drr::open_simulated(devices);
                    let comm = Comm::new(t, Duration::from_secs(20));
                    let mut c = ClusterRenderer::new(&exec, graph, volume(), setup(r), comm)?;
                    let frames = body(r, &mut c)?;
                    let info = c.ranks()[r].clone();
                    Ok::<_, ClusterError>((frames, info))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("rank thread"))
            .collect()
    });
    let mut run = Run {
        images: Vec::new(),
        bricks: Vec::new(),
        results: Vec::new(),
        read: Vec::new(),
    };
    for (r, o) in outs.into_iter().enumerate() {
        match o {
            Ok((frames, info)) => {
                if r == 0 {
                    run.images = frames.into_iter().filter_map(|f| f.image).collect();
                }
                run.bricks.push(info.parts.len());
                run.read.push(info.read);
                run.results.push(Ok(()));
            }
            Err(e) => run.results.push(Err(e.to_string())),
        }
    }
    run
}

fn render_all(
    views: Vec<View>,
) -> impl Fn(
    usize,
    &mut ClusterRenderer<SimBackend, LocalTransport>,
) -> Result<Vec<ClusterFrame>, ClusterError>
+ Sync {
    move |_, c| views.iter().map(|v| c.render_view(v)).collect()
}

fn whole() -> ClusterVolume<'static> {
    ClusterVolume::Whole(vol())
}

fn plain(_: usize) -> ClusterSetup<'static> {
    ClusterSetup {
        max_detector: [40, 44],
        ..ClusterSetup::default()
    }
}

fn assert_close(a: &[Image], b: &[Image], bricks: usize, exact: bool, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: image count");
    for (k, (x, y)) in a.iter().zip(b).enumerate() {
        assert_eq!(
            (x.rows, x.cols, x.kind),
            (y.rows, y.cols, y.kind),
            "{what}: view {k}"
        );
        assert!(y.max() > 0.0, "{what}: view {k} is empty");
        if exact {
            assert!(
                x.data == y.data,
                "{what}: view {k} differs by {} (expected equal bits)",
                max_abs_diff(x, y)
            );
        } else {
            let tol = 4.0 * bricks as f32 * f32::EPSILON * y.max();
            assert!(
                max_abs_diff(x, y) <= tol,
                "{what}: view {k} differs by {} > {tol}",
                max_abs_diff(x, y)
            );
        }
    }
}

#[test]
fn every_policy_matches_one_process() {
    let vs = views(3);
    for policy in ["Equal", "LoadBalanced", "MemoryBalanced", "Auto", "Dynamic"] {
        for per_rank in [vec![1, 1], vec![1, 1, 1], vec![2, 1]] {
            let extra = if policy == "Dynamic" {
                ", rebalance_threshold: 0.01, rebalance_frames: 1"
            } else {
                ""
            };
            let g = graph(&format!("policy: {policy}{extra}"), "");
            let (expected, bricks) = single(&g, &per_rank, &vs);
            let run = cluster(&g, &per_rank, &whole, &plain, &render_all(vs.clone()));
            assert!(
                run.results.iter().all(Result::is_ok),
                "{policy} {per_rank:?}: {:?}",
                run.results
            );
            assert_eq!(
                run.bricks.iter().sum::<usize>(),
                bricks,
                "{policy} {per_rank:?}: bricks"
            );
            // One brick per rank: the same sums in the same order. The simulated clock makes
            // calibration deterministic, so the balanced layouts are the same too (Dynamic
            // re-splits from frame times, which are not).
            let exact = run.bricks.iter().all(|&b| b == 1) && policy != "Dynamic";
            assert_close(
                &run.images,
                &expected,
                bricks,
                exact,
                &format!("{policy} on {per_rank:?}"),
            );
        }
    }
}

#[test]
fn gather_and_direct_send_give_the_same_bits() {
    let vs = views(2);
    let g = graph("bricks_per_device: 2", "");
    let mut images = Vec::new();
    for c in [Compositing::Gather, Compositing::DirectSend] {
        let setup = move |_: usize| ClusterSetup {
            max_detector: [40, 44],
            compositing: c,
            ..ClusterSetup::default()
        };
        let run = cluster(&g, &[1, 2, 1], &whole, &setup, &render_all(vs.clone()));
        assert!(
            run.results.iter().all(Result::is_ok),
            "{c:?}: {:?}",
            run.results
        );
        images.push(run.images);
    }
    assert_close(&images[0], &images[1], 1, true, "gather vs direct send");
    let (expected, bricks) = single(&g, &[1, 2, 1], &vs);
    assert_close(
        &images[1],
        &expected,
        bricks,
        false,
        "direct send vs one process",
    );
}

#[test]
fn rank_zero_runs_the_global_filters() {
    let vs = views(2);
    let g = graph(
        "policy: Equal",
        "BeerLambert, Gamma(gamma: 0.8), Window16Auto",
    );
    let (expected, _) = single(&g, &[1, 1, 1], &vs);
    let run = cluster(&g, &[1, 1, 1], &whole, &plain, &render_all(vs));
    assert!(run.results.iter().all(Result::is_ok), "{:?}", run.results);
    assert_eq!(run.images[0].kind, drr::ImageKind::Display16);
    assert_close(&run.images, &expected, 3, true, "filtered");
}

#[test]
fn each_rank_reads_only_its_part_of_a_raw_volume() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ct.mhd");
    drr::io::metaimage::write(&path, &vol(), false).unwrap();
    let vs = views(2);
    let g = graph("policy: Equal, axis: Z", "");
    let (expected, bricks) = single(&g, &[1, 1, 1], &vs);
    let p = path.clone();
    let read = move |r: &Region| {
        drr::io::read_volume_region(&p, &drr::io::Quiet, r).map_err(drr::DrrError::from)
    };
    let read: &'static (dyn Fn(&Region) -> Result<drr::io::PartRead, drr::DrrError> + Sync) =
        Box::leak(Box::new(read));
    let volume = move || ClusterVolume::Read(read);
    let run = cluster(&g, &[1, 1, 1], &volume, &plain, &render_all(vs));
    assert!(run.results.iter().all(Result::is_ok), "{:?}", run.results);
    let total = vol().voxel_count();
    for (r, region) in run.read.iter().enumerate() {
        let region = region.unwrap_or_else(|| panic!("rank {r} read the whole volume"));
        // A third of the slices, and the halo the trilinear march reads.
        assert!(region.voxels() < total / 2, "rank {r} read {region:?}");
        assert_eq!(
            (
                region.start[0],
                region.end[0],
                region.start[1],
                region.end[1]
            ),
            (0, 40, 0, 36)
        );
    }
    assert_close(&run.images, &expected, bricks, true, "partial reads");
}

#[test]
fn a_failing_rank_is_named_by_every_rank() {
    let vs = views(3);
    let g = graph("policy: Equal", "");
    let setup = |r: usize| ClusterSetup {
        max_detector: [40, 44],
        fault: Some(Fault {
            rank: 1,
            frame: 1,
            kind: FaultKind::Fail,
        })
        .filter(|_| r == 1),
        ..ClusterSetup::default()
    };
    let run = cluster(&g, &[1, 1, 1], &whole, &setup, &render_all(vs));
    for (r, res) in run.results.iter().enumerate() {
        let e = res.as_ref().expect_err("every rank must stop");
        if r == 1 {
            assert!(e.contains("fault injected at frame 1"), "rank 1: {e}");
        } else {
            assert!(
                e.contains("rank 1 (thread 1) failed: fault injected at frame 1"),
                "rank {r}: {e}"
            );
        }
    }
}

#[test]
fn a_silent_rank_is_named_after_the_timeout() {
    let vs = views(2);
    let g = graph("policy: Equal", "");
    let started = std::time::Instant::now();
    // Rank 2 sets up, then never renders (as if hung or gone).
    let body = move |r: usize, c: &mut ClusterRenderer<SimBackend, LocalTransport>| {
        c.comm().timeout = Duration::from_millis(500);
        if r == 2 {
            Ok(Vec::new())
        } else {
            vs.iter().map(|v| c.render_view(v)).collect()
        }
    };
    let run = cluster(&g, &[1, 1, 1], &whole, &plain, &body);
    assert!(
        started.elapsed() < Duration::from_secs(30),
        "took {:?}",
        started.elapsed()
    );
    let e0 = run.results[0].as_ref().expect_err("rank 0 must stop");
    assert!(
        e0.contains("rank 2 did not answer within") && e0.contains("compositing frame 0"),
        "{e0}"
    );
    // Rank 1 waits longer for rank 0 than rank 0 for the others, so it names rank 0.
    let e1 = run.results[1].as_ref().expect_err("rank 1 must stop");
    assert!(e1.contains("did not answer"), "{e1}");
}

#[test]
fn a_rank_with_another_graph_is_refused() {
    let g0 = graph("policy: Equal", "");
    let g1 = graph("policy: Equal, bricks_per_device: 2", "");
    let group = local_group(2);
    let results: Vec<String> = std::thread::scope(|s| {
        let hs: Vec<_> = group
            .into_iter()
            .enumerate()
            .map(|(r, t)| {
                let g = if r == 0 { g0.clone() } else { g1.clone() };
                s.spawn(move || {
                    let exec = drr::open_simulated(vec![device(r)]);
                    let comm = Comm::new(t, Duration::from_secs(20));
                    match ClusterRenderer::new(&exec, &g, whole(), plain(r), comm) {
                        Ok(_) => "ok".to_string(),
                        Err(e) => e.to_string(),
                    }
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for r in results {
        assert!(r.contains("rank 1 (thread 1) renders another graph"), "{r}");
    }
}

#[test]
fn the_merged_trace_has_a_process_group_per_rank_and_the_compositing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("trace.json");
    let g = graph("policy: Equal", "BeerLambert");
    let vs = views(2);
    let p = path.clone();
    let body = move |r: usize, c: &mut ClusterRenderer<SimBackend, LocalTransport>| {
        let frames = vs
            .iter()
            .map(|v| c.render_view(v))
            .collect::<Result<Vec<_>, _>>()?;
        let written = c.write_trace(&p)?;
        assert_eq!(written.is_some(), r == 0);
        Ok(frames)
    };
    let setup = |_: usize| ClusterSetup {
        max_detector: [40, 44],
        trace: true,
        ..ClusterSetup::default()
    };
    let run = cluster(&g, &[1, 2], &whole, &setup, &body);
    assert!(run.results.iter().all(Result::is_ok), "{:?}", run.results);
    let t: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let events = t["traceEvents"].as_array().unwrap();
    let names: Vec<&str> = events
        .iter()
        .filter(|e| e["name"] == "process_name")
        .map(|e| e["args"]["name"].as_str().unwrap())
        .collect();
    for want in [
        "rank 0 (thread 0): host",
        "rank 1 (thread 1): host",
        "rank 1 (thread 1): cpu1",
    ] {
        assert!(
            names.iter().any(|n| n.starts_with(want)),
            "{want} not in {names:?}"
        );
    }
    let spans = |rank: u64, name: &str| {
        events
            .iter()
            .filter(|e| e["cat"] == "mpi" && e["name"] == name && e["args"]["rank"] == rank)
            .count()
    };
    for rank in [0, 1] {
        // Two frames, each with its exchange; rank 0 also filtered.
        assert_eq!(spans(rank, "mpi: exchange"), 2, "rank {rank}");
    }
    assert_eq!(spans(0, "mpi: global filter (rank 0)"), 2);
    // Ranks' pids do not collide: every pid belongs to one rank's group.
    let pids: std::collections::BTreeSet<u64> =
        events.iter().filter_map(|e| e["pid"].as_u64()).collect();
    assert!(pids.iter().all(|p| (1000..3000).contains(p)), "{pids:?}");
    assert!(
        t["otherData"]["clock_offsets_to_rank0"]
            .as_array()
            .unwrap()
            .len()
            == 2
    );
}

#[test]
fn a_rank_without_bricks_adds_nothing() {
    // A layout over two devices of which this process owns none: no parts, a zero image.
    let g = graph("policy: Equal", "");
    let exec = drr::open_simulated(vec![device(0)]);
    let all: Vec<drr::engine::DeviceInfo> = drr::open_simulated(vec![device(0), device(1)])
        .devices()
        .to_vec();
    let share = drr::engine::SharedSplit {
        devices: all,
        weights: vec![1.0, 1.0],
        local: vec![None, None],
    };
    let setup = Setup {
        max_detector: [40, 44],
        share: Some(share),
        ..Setup::default()
    };
    let mut r = Renderer::with(&exec, g, vol(), setup).unwrap();
    assert!(r.plan().parts.is_empty());
    let img = r.render_view_frame(&views(1)[0]).unwrap().0;
    assert!(img.data.iter().all(|&v| v == 0.0));
}

#[test]
fn region_reads_match_whole_reads_inside_the_region() {
    let dir = tempfile::tempdir().unwrap();
    let v = vol();
    let region = Region {
        start: [3, 5, 7],
        end: [31, 20, 19],
    };
    for (name, compress) in [
        ("a.mha", false),
        ("b.mhd", false),
        ("c.nrrd", false),
        ("d.nhdr", false),
        ("e.mha", true),
        ("f.nrrd", true),
    ] {
        let path = dir.path().join(name);
        if name.ends_with("nrrd") || name.ends_with("nhdr") {
            drr::io::nrrd::write(&path, &v, compress).unwrap();
        } else {
            drr::io::metaimage::write(&path, &v, compress).unwrap();
        }
        let whole = drr::io::read_volume(&path, &drr::io::Quiet).unwrap();
        let part = drr::io::read_volume_region(&path, &drr::io::Quiet, &region).unwrap();
        assert_eq!(
            part.whole, compress,
            "{name}: compressed data is read whole, raw data in part"
        );
        assert_eq!(part.volume.grid(), whole.grid(), "{name}");
        let [nx, ny, nz] = whole.dims;
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let inside =
                        (0..3).all(|a| (region.start[a]..region.end[a]).contains(&[x, y, z][a]));
                    let want = if inside || compress {
                        whole.at(x, y, z)
                    } else {
                        0.0
                    };
                    assert_eq!(part.volume.at(x, y, z), want, "{name} ({x}, {y}, {z})");
                }
            }
        }
        // The grid alone.
        let empty = drr::io::read_volume_region(&path, &drr::io::Quiet, &Region::EMPTY).unwrap();
        assert_eq!(empty.volume.dims, whole.dims);
    }
}
