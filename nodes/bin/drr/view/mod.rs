//! `drr view`: a local web page showing the DRR, turned with the mouse at the rate the devices
//! give. An application of the library beside `render`: the volume, graph and first view come
//! from the same flags (resolved by `job.rs`), frames from [`drr::Renderer`].
//!
//! | file | job |
//! |---|---|
//! | `mod.rs` | the subcommand: resolve, load, bind, start the render loop, serve |
//! | `server.rs` | HTTP routes (the page, embedded) and one WebSocket per tab |
//! | `session.rs` | the render loop: latest-wins slots per tab, one renderer per configuration |
//! | `protocol.rs` | the messages: requests checked, notices, binary frames |
//! | `save.rs` | the save buttons: PNG/NPY through `drr::output`, the RON scene file |
//! | `page.html`, `page.js`, `page.css` | the page: plain JavaScript, nothing from the network |
//!
//! Crates: **axum** (on **tokio**) serves the page and the WebSockets. The synchronous pair
//! tiny_http + tungstenite was the first choice, but tiny_http's upgrade hands back one
//! `Box<dyn Read + Write>` that can neither be split nor given a read timeout, so a tab's
//! connection could not wait for the page's next request while the render loop sends it a
//! frame without polling or a second socket. With axum each tab is a small task that waits
//! on the socket, its notices and its frame slot at once (`tokio::select!`); the renderer
//! stays on one ordinary thread. axum is maintained by the tokio project; only its `http1`,
//! `tokio` and `ws` features are built, on a current-thread runtime. **serde_path_to_error**
//! names the field of a bad request (`state.gantry_deg: invalid type: null`). `--open` runs
//! the platform's opener (`xdg-open`, `open`) rather than pulling in a crate for one call.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;

use drr::brick::Model;
use drr::geometry::ConeBeam;
use drr::vocab::{DrrNode, GlobalOp, Policy};
use drr::{DrrError, DrrGraph, Volume};

use crate::args::{RenderArgs, ViewArgs};
use crate::job::{Job, cone_beam, job_graph, resolve};
use crate::progress::Bar;
use crate::usage;

mod protocol;
mod save;
mod server;
mod session;

/// What is being viewed, fixed for the server's life: the volume, how to build its graph,
/// the first view, and where saves go.
pub struct Subject {
    /// The flags as `render` takes them (for `job_graph`).
    args: RenderArgs,
    /// The resolved job, with `exponential` off: the page switches it per renderer.
    job: Job,
    /// The flags (or scene, or graph) asked for exp(-line integral) at the start.
    exponential: bool,
    volume: Arc<Volume>,
    volume_desc: String,
    /// The first view; the page turns it (gantry, tilt) and zooms it.
    base_cone: ConeBeam,
    save_dir: PathBuf,
}

impl Subject {
    /// The graph as `render` builds it (the file is read again, so edits show at a rebuild).
    fn graph(&self) -> Result<DrrGraph, DrrError> {
        let mut notes = Vec::new();
        job_graph(&self.args, &self.job, &mut notes)
    }

    /// The graph with the page's ray model, step, exponential and policy.
    fn graph_for(
        &self,
        model: &Model,
        step_voxels: f32,
        exponential: bool,
        policy: Policy,
    ) -> Result<DrrGraph, DrrError> {
        let mut graph = self.graph()?;
        let opts = drr::scene::RenderOptions {
            model: Some(*model),
            step_voxels: Some(step_voxels),
            hu_conversion: None,
            exponential,
        };
        drr::scene::apply_options(&mut graph, &opts)?;
        let ids: Vec<_> = graph.nodes().map(|(i, _)| i).collect();
        for i in ids {
            if let DrrNode::Decompose(d) = graph.node_mut(i) {
                d.policy = policy;
            }
        }
        if !exponential {
            // A graph may bring its own Beer-Lambert step: switching exponential off drops it.
            let out = graph.output;
            if let DrrNode::GlobalFilter(g) = graph.node_mut(out) {
                if g.ops.first() == Some(&GlobalOp::BeerLambert) {
                    g.ops.remove(0);
                }
            }
        }
        Ok(graph)
    }
}

/// The graph's ray model, step and balancing policy (the first march's and split's).
fn graph_choices(graph: &DrrGraph) -> (Model, f32, Policy) {
    let mut model = (Model::Trilinear, 0.5);
    let mut policy = Policy::default();
    for (_, n) in graph.nodes() {
        match &n.node {
            DrrNode::RayMarch(r) => model = (r.model, r.step_voxels),
            DrrNode::Decompose(d) => policy = d.policy,
            _ => {}
        }
    }
    (model.0, model.1, policy)
}

fn has_beer_lambert(graph: &DrrGraph) -> bool {
    match &graph.node(graph.output).node {
        DrrNode::GlobalFilter(g) => g.ops.first() == Some(&GlobalOp::BeerLambert),
        _ => false,
    }
}

/// Gantry and tilt (degrees) of a cone-beam view: from its detector normal when it has one.
fn angles_of(cone: &ConeBeam) -> (f64, f64) {
    match cone.nrm {
        None => (cone.gantry_angle_deg, 0.0),
        Some(n) => {
            let n = drr::geometry::normalize(n);
            // source_direction() = (cos g cos t, -sin g cos t, sin t)
            let tilt = n[2].clamp(-1.0, 1.0).asin().to_degrees();
            let gantry = (-n[1]).atan2(n[0]).to_degrees();
            (gantry, tilt)
        }
    }
}

/// The cone-beam view of a request: the first view turned to the gantry angle and tilted out
/// of the axial plane (the detector's up tilts with it), its field of view divided by zoom.
/// Without tilt it is plain plastimatch geometry (gantry angle, vup +z), which the saved scene
/// file then reads as.
fn cone_for(base: &ConeBeam, s: &protocol::ViewState) -> ConeBeam {
    let (g, t) = (s.gantry_deg.to_radians(), s.tilt_deg.to_radians());
    let (nrm, vup) = if s.tilt_deg == 0.0 {
        (None, [0.0, 0.0, 1.0])
    } else {
        (
            Some([t.cos() * g.cos(), -t.cos() * g.sin(), t.sin()]),
            [-t.sin() * g.cos(), t.sin() * g.sin(), t.cos()],
        )
    };
    let [r0, c0] = base.dim;
    let [rows, cols] = s.dim;
    ConeBeam {
        dim: s.dim,
        detector_size_mm: base.detector_size_mm.map(|d| d / s.zoom),
        // Where the central ray hits stays at the same place of the detector.
        image_center_px: base
            .image_center_px
            .map(|[r, c]| [r * rows as f64 / r0 as f64, c * cols as f64 / c0 as f64]),
        gantry_angle_deg: s.gantry_deg,
        nrm,
        vup,
        ..base.clone()
    }
}

/// The flags of `view` as `render` takes them, so the job and graph resolve the same way (the
/// viewer renders no physics: it turns the plain DRR).
fn render_args(a: &ViewArgs) -> RenderArgs {
    RenderArgs {
        devices: a.devices.clone(),
        ..RenderArgs::of(a.graph.clone(), a.volume.clone())
    }
}

/// The first view: the scene file's (cone-beam) or the geometry flags'.
fn first_cone(a: &ViewArgs) -> Result<ConeBeam, DrrError> {
    let Some(path) = &a.volume.scene else {
        return cone_beam(&a.volume.geometry);
    };
    let scene = drr::scene::SceneFile::load(path)?;
    match scene.views.first() {
        Some(drr::scene::ViewSpec::ConeBeam(c)) => {
            c.validate()?;
            Ok(c.clone())
        }
        _ => Err(usage(format!(
            "--scene {}: drr view turns a cone-beam view; the first view is a camera or matrix",
            path.display()
        ))),
    }
}

pub fn view(a: &ViewArgs) -> Result<(), DrrError> {
    let args = render_args(a);
    let mut job = resolve(&args)?;
    let base_cone = first_cone(a)?;
    if job.views.len() > 1 {
        eprintln!("note: drr view shows one view at a time; it starts from the first");
    }
    if !a.save_dir.is_dir() {
        return Err(usage(format!(
            "--save-dir {}: not a folder",
            a.save_dir.display()
        )));
    }
    // Exponential is the page's switch, applied per renderer (see Subject::graph_for).
    let mut exponential = std::mem::take(&mut job.options.exponential);
    let mut notes = Vec::new();
    let graph = job_graph(&args, &job, &mut notes)?;
    for n in notes {
        eprintln!("note: {n}");
    }
    exponential |= has_beer_lambert(&graph);
    drop(graph);

    // Bind before the volume is read: a port in use is found at once.
    let addr = SocketAddr::new(a.bind, a.port);
    let listener = std::net::TcpListener::bind(addr).map_err(|source| DrrError::System {
        what: format!("--bind {} --port {}", a.bind, a.port),
        source,
    })?;
    let port = listener.local_addr().map_or(a.port, |l| l.port());
    if !a.bind.is_loopback() {
        eprintln!(
            "warning: --bind {}: the viewer is reachable from other machines; whoever \
             reaches it can drive the renderer and write files into --save-dir {}",
            a.bind,
            a.save_dir.display()
        );
    }

    let bar = Bar::new();
    let (part, volume_desc) = job.load(None, &bar)?;
    // The flags' default isocentre is the volume's centre, as in `drr render`.
    let mut base_cone = base_cone;
    if job.isocenter_at_centre {
        base_cone.isocenter_mm = part.volume.grid().centre_mm();
    }
    let subject = Arc::new(Subject {
        args,
        job,
        exponential,
        volume: Arc::new(part.volume),
        volume_desc,
        base_cone,
        save_dir: a.save_dir.clone(),
    });

    let hub = Arc::new(session::Hub::default());
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let (s, h) = (subject.clone(), hub.clone());
    std::thread::Builder::new()
        .name("drr-view-render".into())
        .spawn(move || session::run(s, h, ready_tx))
        .map_err(|source| DrrError::System {
            what: "cannot start the render thread".into(),
            source,
        })?;
    let ready = ready_rx
        .recv()
        .map_err(|_| DrrError::other("the render thread ended before its first renderer"))??;

    let shown = match a.bind {
        IpAddr::V4(v4) if v4.is_unspecified() => IpAddr::V4(Ipv4Addr::LOCALHOST),
        ip => ip,
    };
    let url = format!("http://{}/", SocketAddr::new(shown, port));
    let on: Vec<&str> = ready
        .initial
        .devices
        .iter()
        .map(|&d| ready.devices[d].label.as_str())
        .collect();
    println!(
        "drr view: {} on {} ({}); Ctrl-C stops",
        subject.volume_desc,
        on.join(", "),
        ready.backend
    );
    println!("{url}");
    use std::io::Write;
    let _ = std::io::stdout().flush();
    if a.open {
        open_browser(&url);
    }

    let app = Arc::new(server::App::new(hub, subject, ready, a.bind));
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|source| DrrError::System {
            what: "cannot start the server".into(),
            source,
        })?;
    runtime
        .block_on(server::serve(listener, app))
        .map_err(|source| DrrError::System { what: url, source })
}

/// Opens `url` with the platform's opener; a failure only warns (the URL is printed).
fn open_browser(url: &str) {
    let (program, args): (&str, Vec<&str>) = if cfg!(target_os = "macos") {
        ("open", vec![url])
    } else if cfg!(windows) {
        ("cmd", vec!["/C", "start", "", url])
    } else {
        ("xdg-open", vec![url])
    };
    let child = std::process::Command::new(program)
        .args(&args)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn();
    match child {
        Ok(mut c) => {
            std::thread::spawn(move || c.wait());
        }
        Err(e) => eprintln!("warning: --open: cannot run {program} ({e}); open {url} yourself"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(gantry_deg: f64, tilt_deg: f64) -> protocol::ViewState {
        protocol::ViewState {
            gantry_deg,
            tilt_deg,
            zoom: 2.0,
            pose: [0.0; 6],
            model: Model::Trilinear,
            step_voxels: 0.5,
            exponential: false,
            devices: vec![0],
            policy: Policy::Auto,
            dim: [64, 32],
            bits: 16,
        }
    }

    #[test]
    fn untilted_views_are_plain_plastimatch_geometry() {
        let base = ConeBeam::default();
        let c = cone_for(&base, &state(30.0, 0.0));
        assert_eq!(c.nrm, None);
        assert_eq!(c.gantry_angle_deg, 30.0);
        assert_eq!(c.detector_size_mm, [300.0, 300.0]);
        assert_eq!(c.dim, [64, 32]);
        assert_eq!(angles_of(&c), (30.0, 0.0));
    }

    #[test]
    fn tilt_moves_the_source_towards_the_head_and_reads_back() {
        let base = ConeBeam::default();
        let c = cone_for(&base, &state(120.0, 25.0));
        let n = c.source_direction();
        assert!(n[2] > 0.4, "{n:?}");
        // The detector's up stays perpendicular to the central ray.
        assert!(drr::geometry::dot(n, c.vup).abs() < 1e-12);
        let (g, t) = angles_of(&c);
        assert!(
            (g - 120.0).abs() < 1e-9 && (t - 25.0).abs() < 1e-9,
            "{g} {t}"
        );
        // At a small tilt the view is next to the untilted one.
        let a = cone_for(&base, &state(120.0, 1e-9)).projection();
        let b = cone_for(&base, &state(120.0, 0.0)).projection();
        for k in 0..3 {
            assert!((a.pixel00_in_world[k] - b.pixel00_in_world[k]).abs() < 1e-6);
        }
    }
}
