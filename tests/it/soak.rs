//! Soak: an embedded render loop of 10,000 frames with changing poses, on the simulated backend
//! and on the first OpenCL device. Resident memory stays flat (/proc/self/statm), no device
//! object leaks (the simulated backend's allocated bytes; OpenCL reference counts of each
//! context and queue, which every memory object, program and command in flight holds), and
//! the same pose gives the same image, bit for bit, at any point of the loop.
//!
//! The test runs in a process of its own (common::child), so that no other test moves the
//! resident set.

use crate::common::*;

use std::sync::Arc;

use drr::engine::{Backend, Executor};
use drr::geometry::{ConeBeam, Pose};
use drr::{Renderer, Volume};

const FRAMES: usize = 10_000;
/// Distinct poses, visited in a scrambled order (frame x 7 mod 61): every pose recurs every
/// 61 frames, after 60 others.
const POSES: usize = 61;
/// Frames before the first measurement: every pose seen, every cache warm.
const WARMUP: usize = 1_000;
/// Growth of the resident set allowed after the warm-up: the allocator's slack. A leak of 256
/// bytes a frame would be 2.2 MiB by the end.
const RSS_SLACK_BYTES: u64 = 2 << 20;

/// The resident set, from /proc/self/statm (pages) and the kernel's page size (smaps).
fn resident_bytes() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").expect("/proc/self/statm");
    let pages: u64 = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
    pages * page_bytes()
}

fn page_bytes() -> u64 {
    static PAGE: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *PAGE.get_or_init(|| {
        let smaps = std::fs::read_to_string("/proc/self/smaps").unwrap_or_default();
        let kb = smaps.lines().find_map(|l| {
            l.strip_prefix("KernelPageSize:")?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        });
        kb.map_or(4096, |kb: u64| kb * 1024)
    })
}

fn pose(k: usize) -> Pose {
    let a = k as f64;
    Pose {
        rotation_deg: [
            (a * 7.3) % 40.0 - 20.0,
            (a * 11.9) % 360.0,
            (a * 3.1) % 10.0 - 5.0,
        ],
        translation_mm: [
            (a * 0.37) % 3.0 - 1.5,
            (a * 0.53) % 2.0 - 1.0,
            (a * 0.29) % 2.5 - 1.25,
        ],
        centre_mm: None,
    }
}

/// `objects()` once two readings 5 ms apart agree: PoCL lets go of a finished command's queue
/// on its own threads, a moment after the frame (more often with two compute queues), so a
/// single reading can catch one still held. A leak reads the same every time.
fn settled<O: PartialEq>(objects: &impl Fn() -> O) -> O {
    let mut last = objects();
    for _ in 0..20 {
        std::thread::sleep(std::time::Duration::from_millis(5));
        let now = objects();
        if now == last {
            break;
        }
        last = now;
    }
    last
}

/// Renders FRAMES frames; `objects` reports the backend's live objects, compared after the
/// warm-up's last frame and after the last frame of the same pose (a frame's commands, which
/// hold their queue until the next frame, depend on the pose: a brick that misses the view
/// launches nothing).
fn soak<B: Backend, O: PartialEq + std::fmt::Debug>(
    exec: &Executor<B>,
    name: &str,
    objects: impl Fn() -> O,
) {
    let vol: Arc<Volume> = volume([6, 5, 4], [1.0, 1.2, 0.9], [-2.5, -3.0, -1.4], |x, y, z| {
        0.01 * (1 + x + 2 * y + 3 * z) as f32
    });
    let view = ConeBeam {
        sad_mm: 100.0,
        sid_mm: 150.0,
        dim: [8, 8],
        detector_size_mm: [20.0, 20.0],
        isocenter_mm: vol.centre_mm(),
        ..ConeBeam::default()
    }
    .projection();
    let graph =
        Arc::new(drr::parse_graph("soak", &march_graph("Exact", 1.0, 2, "Buffer")).unwrap());
    let mut r = Renderer::new(exec, graph, vol.clone(), [view.rows, view.cols]).unwrap();
    let mut first: Vec<Option<Vec<f32>>> = vec![None; POSES];
    let (mut rss0, mut objects0, mut objects1) = (0, None, None);
    let mut rss = Vec::new();
    for frame in 0..FRAMES {
        let k = frame * 7 % POSES;
        let img = r
            .render_posed(&view, &pose(k))
            .unwrap_or_else(|e| panic!("{name} frame {frame}: {e}"));
        match &first[k] {
            None => {
                assert!(
                    img.data.iter().any(|&v| v > 0.0),
                    "{name} pose {k}: the volume must be in view"
                );
                first[k] = Some(img.data);
            }
            Some(want) => {
                assert!(
                    img.data == *want,
                    "{name} frame {frame}: pose {k} changed its image"
                );
            }
        }
        if frame + 1 == WARMUP {
            rss0 = resident_bytes();
            objects0 = Some(settled(&objects));
        } else if frame + 1 > WARMUP && frame % POSES == (WARMUP - 1) % POSES {
            objects1 = Some(settled(&objects));
        }
        if (frame + 1) % 1000 == 0 {
            rss.push(resident_bytes() / 1024);
        }
    }
    assert!(first.iter().all(Option::is_some));
    let grown = resident_bytes().saturating_sub(rss0);
    eprintln!(
        "{name}: resident KiB every 1000 frames {rss:?}; objects {:?}",
        objects()
    );
    assert!(
        grown <= RSS_SLACK_BYTES,
        "{name}: resident set grew {grown} B after the warm-up: {rss:?} KiB"
    );
    assert_eq!(
        objects1.unwrap(),
        objects0.unwrap(),
        "{name}: device objects leaked"
    );
}

#[test]
fn ten_thousand_frames_flat_memory_no_leaks_same_images() {
    if !in_child!(&[]) {
        return;
    }
    let exec = sim(1);
    soak(&exec, "sim", || exec.backend().allocated_bytes(0));
    drop(exec);

    let Some(exec) = opencl_one() else { return };
    // The counts see objects: a buffer holds its context until dropped.
    let counts = || exec.backend().reference_counts();
    let before = counts();
    let buf = exec
        .backend()
        .alloc(
            drr::engine::DeviceId(0),
            &drr::engine::MemDesc::buffer_f32(16),
            "probe",
        )
        .unwrap();
    let held = counts();
    drop(buf);
    assert_eq!(
        held[0][0],
        before[0][0] + 1,
        "a buffer must hold its context: {before:?} then {held:?}"
    );
    assert_eq!(counts(), before);
    soak(&exec, "opencl", counts);
}
