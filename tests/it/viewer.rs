//! `drr view` in a real browser: headless Chromium driven through chromedriver (WebDriver,
//! with the fantoccini crate) against the viewer on a small phantom. One browser session goes
//! through issue 21's list in order (each step says what failed): the page loads, the first
//! image arrives and is not blank, a drag turns it, a slider windows it, the fps readout
//! moves, the saves write a PNG that decodes and a scene file that `drr render` turns back
//! into the same image, malformed requests are answered with an error and the next frame still
//! comes, a second tab has its own view and goes on when the first is closed, and the browser
//! console has no errors.
//!
//! Skipped, with a message, when chromium or chromedriver is missing (`.ci/run` installs
//! Debian's `chromium` and `chromium-driver`).
//!
//! `viewer_measure` (ignored: it is a measurement, not a test) prints the frame rate and the
//! delay from a mouse event to its frame as the page measures them, at the test's scene and at
//! a 256x256x160 phantom on a 512x512 detector:
//! `cargo test --release --test it -- --ignored --nocapture viewer::viewer_measure`.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use fantoccini::actions::{InputSource, MOUSE_BUTTON_LEFT, MouseActions, PointerAction};
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{Value, json};

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

/// A child process killed when the test ends, however it ends.
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Both programs, or why the test cannot run.
fn browser_tools() -> Result<(), String> {
    for p in [CHROMIUM, CHROMEDRIVER] {
        if !Path::new(p).exists() {
            return Err(format!(
                "{p} is missing (Debian: apt-get install chromium chromium-driver)"
            ));
        }
    }
    Ok(())
}

/// Reads `child`'s stream on a thread: lines go to `lines`; the whole text is kept for
/// messages.
fn lines_of(
    stream: impl Read + Send + 'static,
) -> (
    mpsc::Receiver<String>,
    std::sync::Arc<std::sync::Mutex<String>>,
) {
    let (tx, rx) = mpsc::channel();
    let all = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let keep = all.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            keep.lock().unwrap().push_str(&format!("{line}\n"));
            let _ = tx.send(line);
        }
    });
    (rx, all)
}

fn wait_line(
    rx: &mpsc::Receiver<String>,
    what: &str,
    f: impl Fn(&str) -> Option<String>,
) -> String {
    let deadline = Instant::now() + Duration::from_secs(90);
    while let Some(left) = deadline.checked_duration_since(Instant::now()) {
        match rx.recv_timeout(left) {
            Ok(line) => {
                if let Some(v) = f(&line) {
                    return v;
                }
            }
            Err(_) => break,
        }
    }
    panic!("{what}: not printed");
}

struct Viewer {
    process: Killed,
    url: String,
    stderr: std::sync::Arc<std::sync::Mutex<String>>,
}

/// Starts `drr view` on a free port; returns once it printed its URL.
fn start_viewer(phantom: &str, dim: &str, save_dir: &Path) -> Viewer {
    let mut child = Command::new(env!("CARGO_BIN_EXE_drr"))
        .args([
            "view",
            "--port",
            "0",
            "--phantom",
            phantom,
            "--dim",
            dim,
            "--save-dir",
        ])
        .arg(save_dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("drr view starts");
    let (out, _) = lines_of(child.stdout.take().unwrap());
    let (_, stderr) = lines_of(child.stderr.take().unwrap());
    let process = Killed(child);
    let url = wait_line(&out, "drr view's URL", |l| {
        l.starts_with("http://127.0.0.1:")
            .then(|| l.trim().to_string())
    });
    Viewer {
        process,
        url,
        stderr,
    }
}

/// chromedriver on a free port and a headless Chromium session with the browser log on.
async fn start_browser(profile: &Path) -> (Killed, Client) {
    let mut child = Command::new(CHROMEDRIVER)
        .arg("--port=0")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    let (out, _) = lines_of(child.stdout.take().unwrap());
    let driver = Killed(child);
    let port = wait_line(&out, "chromedriver's port", |l| {
        l.strip_prefix("ChromeDriver was started successfully on port ")
            .map(|p| p.trim_end_matches('.').to_string())
    });
    let caps = json!({
        "browserName": "chrome",
        "goog:chromeOptions": {
            "binary": CHROMIUM,
            // The network is closed here: without the background-networking flags Chromium
            // keeps trying to reach Google.
            "args": [
                "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", "--window-size=1400,1000",
                format!("--user-data-dir={}", profile.display()),
            ],
        },
        "goog:loggingPrefs": {"browser": "ALL"},
    });
    let caps = match caps {
        Value::Object(m) => m,
        _ => unreachable!(),
    };
    let connector = hyper_util::client::legacy::connect::HttpConnector::new();
    let client = ClientBuilder::new(connector)
        .capabilities(caps)
        .connect(&format!("http://127.0.0.1:{port}"))
        .await
        .expect("a WebDriver session");
    (driver, client)
}

/// chromedriver's browser log (the console), which it keeps per session.
#[derive(Debug)]
struct BrowserLog;

impl fantoccini::wd::WebDriverCompatibleCommand for BrowserLog {
    fn endpoint(
        &self,
        base: &url::Url,
        session: Option<&str>,
    ) -> Result<url::Url, url::ParseError> {
        base.join(&format!("session/{}/se/log", session.unwrap_or_default()))
    }
    fn method_and_body(&self, _: &url::Url) -> (http::Method, Option<String>) {
        (http::Method::POST, Some(r#"{"type": "browser"}"#.into()))
    }
}

/// Console entries at level SEVERE (errors), as text.
async fn console_errors(c: &Client) -> Vec<String> {
    let log = c.issue_cmd(BrowserLog).await.expect("the browser log");
    log.as_array()
        .expect("log entries")
        .iter()
        .filter(|e| e["level"] == "SEVERE")
        .map(|e| e.to_string())
        .collect()
}

async fn js(c: &Client, script: &str) -> Value {
    c.execute(script, vec![])
        .await
        .unwrap_or_else(|e| panic!("{script}: {e}"))
}

/// Polls `script` until it returns true.
async fn wait_js(c: &Client, what: &str, script: &str) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        if js(c, script).await == Value::Bool(true) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{what}: still not so after 30 s ({script})");
}

async fn text(c: &Client, id: &str) -> String {
    let v = js(
        c,
        &format!("return document.getElementById('{id}').textContent"),
    )
    .await;
    v.as_str().unwrap_or_default().to_string()
}

async fn frames(c: &Client) -> u64 {
    js(c, "return drrView.frames").await.as_u64().unwrap()
}

/// The canvas's grey levels: (min, max, distinct values, a checksum of all of them).
async fn canvas(c: &Client) -> (u64, u64, u64, u64) {
    let v = js(
        c,
        "const c = document.getElementById('image');
         const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
         let lo = 255, hi = 0, sum = 0; const seen = new Set();
         for (let i = 0; i < d.length; i += 4) {
           lo = Math.min(lo, d[i]); hi = Math.max(hi, d[i]); seen.add(d[i]);
           sum = (sum * 31 + d[i]) % 1000000007;
         }
         return [lo, hi, seen.size, sum];",
    )
    .await;
    let n = |k: usize| v[k].as_u64().unwrap();
    (n(0), n(1), n(2), n(3))
}

/// A left-button drag on the canvas: from its centre by (dx, dy) px in `steps` moves of
/// `step_ms` each.
async fn drag(c: &Client, dx: f64, dy: f64, steps: u32, step_ms: u64) {
    let canvas = c.find(Locator::Id("image")).await.unwrap();
    let mut mouse = MouseActions::new("mouse".into())
        .then(PointerAction::MoveToElement {
            element: canvas,
            duration: None,
            x: 0.0,
            y: 0.0,
        })
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        });
    for _ in 0..steps {
        mouse = mouse.then(PointerAction::MoveBy {
            duration: Some(Duration::from_millis(step_ms)),
            x: dx / steps as f64,
            y: dy / steps as f64,
        });
    }
    mouse = mouse.then(PointerAction::Up {
        button: MOUSE_BUTTON_LEFT,
    });
    c.perform_actions(mouse).await.expect("the drag");
}

async fn click(c: &Client, id: &str) {
    c.find(Locator::Id(id))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
}

/// A NumPy float32 (rows, cols) file's shape and values.
fn read_npy(path: &Path) -> ([usize; 2], Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{}", path.display());
    let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + len]).unwrap();
    assert!(header.contains("'<f4'"), "{header}");
    let shape: Vec<usize> = header[header.find("'shape': (").unwrap() + 10..]
        .split(')')
        .next()
        .unwrap()
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let data = bytes[10 + len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    ([shape[0], shape[1]], data)
}

/// The path in the page's "saved ..." line once it names a file ending in `ext`.
async fn saved(c: &Client, ext: &str) -> PathBuf {
    let script =
        format!("return /saved .*\\.{ext} /.test(document.getElementById('saved').textContent)");
    wait_js(c, &format!("the page reports a saved .{ext}"), &script).await;
    let line = text(c, "saved").await;
    let path = line
        .strip_prefix("saved ")
        .and_then(|s| s.split(&format!(".{ext} ")).next())
        .unwrap();
    PathBuf::from(format!("{path}.{ext}"))
}

/// The page's element `id`, as JavaScript.
fn el(id: &str) -> String {
    format!("document.getElementById('{id}')")
}

/// Sends `edit`ed copies of the tab's state, as the page's own socket would, and waits for
/// the error each one gets on the page.
async fn bad_view(c: &Client, edit: &str, expect: &str) {
    let script = format!(
        "const s = structuredClone(drrView.state); {edit};
         drrView.socket.send(JSON.stringify({{type: 'view', id: 1e6, state: s}}));
         return true"
    );
    js(c, &script).await;
    let shown = format!(
        "return !{e}.hidden && {e}.textContent.includes({expect:?})",
        e = el("error")
    );
    wait_js(c, &format!("the error for `{edit}`"), &shown).await;
}

/// The page loads and its first image arrives, not blank, with the plan and shares shown.
async fn first_image(c: &Client, url: &str) -> u64 {
    c.goto(url).await.expect("the page loads");
    assert_eq!(c.title().await.unwrap(), "drr view");
    let first = "return window.drrView !== undefined && drrView.frames >= 1";
    wait_js(c, "the first frame", first).await;
    let (lo, hi, distinct, sum) = canvas(c).await;
    assert_eq!(js(c, &format!("return {}.width", el("image"))).await, 128);
    assert!(
        hi - lo > 100 && distinct > 20,
        "a blank first image: grey {lo}..{hi}, {distinct} levels"
    );
    let plan = text(c, "plan").await;
    assert!(plan.contains("brick 0 on cpu0"), "the plan readout: {plan}");
    let shares = text(c, "shares").await;
    assert!(shares.contains("march"), "the shares readout: {shares}");
    sum
}

/// A drag turns the gantry: the angle readout and the image change.
async fn drag_turns(c: &Client, first: u64) {
    let angle = text(c, "angle").await;
    assert!(angle.starts_with("gantry 0.0"), "{angle}");
    let before = frames(c).await;
    drag(c, 60.0, 0.0, 6, 30).await;
    let turned = "return Math.abs(drrView.header.gantry_deg - 30) < 1e-6";
    wait_js(c, "the dragged view's frame", turned).await;
    assert!(frames(c).await > before);
    let angle = text(c, "angle").await;
    assert!(
        angle.starts_with("gantry 30.0"),
        "after a 60 px drag: {angle}"
    );
    let (_, _, _, sum) = canvas(c).await;
    assert_ne!(sum, first, "the image did not change with the angle");
}

/// The fps readout counts the frames while the view spins, and falls to 0 after.
async fn fps_moves(c: &Client) {
    let idle = text(c, "fps").await;
    assert!(idle.parse::<u32>().is_ok(), "the fps readout: {idle}");
    click(c, "spin").await;
    let fps = format!("return Number({}.textContent) >= 2", el("fps"));
    wait_js(c, "fps of 2 or more while spinning", &fps).await;
    click(c, "spin").await;
    let still = format!("return {}.textContent === '0'", el("fps"));
    wait_js(c, "fps back to 0 once still", &still).await;
}

/// The width slider changes the window readout and the picture, with no new frame.
async fn slider_windows(c: &Client) {
    let window = text(c, "window").await;
    assert!(window.ends_with("(auto)"), "{window}");
    let (_, _, _, before) = canvas(c).await;
    let n = frames(c).await;
    let width = c.find(Locator::Id("width")).await.unwrap();
    let w = js(
        c,
        &format!("return {}.getBoundingClientRect().width", el("width")),
    )
    .await;
    let slide = MouseActions::new("mouse".into())
        .then(PointerAction::MoveToElement {
            element: width,
            duration: None,
            x: -0.35 * w.as_f64().unwrap(),
            y: 0.0,
        })
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(PointerAction::Up {
            button: MOUSE_BUTTON_LEFT,
        });
    c.perform_actions(slide).await.unwrap();
    let windowed = text(c, "window").await;
    assert!(
        !windowed.contains("auto") && windowed != window,
        "the window after the slider: {windowed} (was {window})"
    );
    let auto = js(c, &format!("return {}.checked", el("auto-window"))).await;
    assert_eq!(auto, false);
    let (_, _, _, after) = canvas(c).await;
    assert_ne!(after, before, "the slider did not change the picture");
    assert_eq!(frames(c).await, n, "windowing asked for a frame");
}

/// "Save" writes a PNG that decodes to the detector's size, through the page's window.
async fn save_png(c: &Client) {
    click(c, "save-png").await;
    let path = saved(c, "png").await;
    let file = std::fs::File::open(&path).unwrap();
    let decoder = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = decoder.read_info().expect("a PNG");
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).expect("PNG pixels");
    assert_eq!((info.width, info.height), (128, 128));
    assert_eq!(info.bit_depth, png::BitDepth::Sixteen);
    let px: Vec<u16> = buf
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    // The slider narrowed the window: both ends are clipped.
    assert!(px.contains(&0) && px.contains(&65535), "the window's ends");
}

/// The saved scene file, rendered by `drr render --scene`, gives the saved values again.
async fn save_scene(c: &Client, dir: &Path) {
    click(c, "save-npy").await;
    let npy = saved(c, "npy").await;
    click(c, "save-scene").await;
    let ron = saved(c, "ron").await;
    let again = dir.join("again.npy");
    let out = Command::new(env!("CARGO_BIN_EXE_drr"))
        .args(["render", "--scene"])
        .arg(&ron)
        // The viewer marches as the graph says; `render` alone takes exact on CPUs.
        .args(["--algorithm", "trilinear", "-o"])
        .arg(&again)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "drr render --scene {}: {}\n{}",
        ron.display(),
        String::from_utf8_lossy(&out.stderr),
        std::fs::read_to_string(&ron).unwrap()
    );
    let (shape, shown) = read_npy(&npy);
    let (shape_again, rendered) = read_npy(&again);
    assert_eq!((shape, shape_again), ([128, 128], [128, 128]));
    let peak = shown.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = shown
        .iter()
        .zip(&rendered)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    // The same device; `drr render` stores int16 voxels where only CPUs render (each voxel
    // within 1/65534 of the brick's largest value), the viewer float32: 3e-5 of the peak here.
    assert!(
        worst <= 1e-4 * peak,
        "the scene file renders another image: max |diff| {worst} of {peak}"
    );
}

/// Another ray model, and exponential, rebuild the renderer (said on the page) and change
/// the image; exponential values lie in (0, 1].
async fn rebuilds(c: &Client) {
    let (_, _, _, before) = canvas(c).await;
    let model = c.find(Locator::Id("model")).await.unwrap();
    model.select_by_value("Exact").await.unwrap();
    let ready = format!(
        "return {}.textContent.startsWith('ready: Exact') && drrView.header !== null",
        el("status")
    );
    wait_js(c, "the exact model's renderer", &ready).await;
    let plan = text(c, "plan").await;
    assert!(
        plan.starts_with("Exact"),
        "the plan readout after the rebuild: {plan}"
    );
    let n = frames(c).await;
    click(c, "exponential").await;
    let exp = format!(
        "return drrView.frames > {n} && drrView.header.range[1] <= 1 && \
         drrView.header.range[0] > 0 && {}.textContent.includes('exponential on')",
        el("status")
    );
    wait_js(c, "an exponential frame", &exp).await;
    let (_, _, _, after) = canvas(c).await;
    assert_ne!(after, before);
}

/// Malformed and absurd requests get an error on the page, and the next frame still comes.
async fn bad_requests(c: &Client) {
    js(c, "drrView.socket.send('{not json'); return true").await;
    let shown = format!(
        "return !{e}.hidden && {e}.textContent.startsWith('bad request')",
        e = el("error")
    );
    wait_js(c, "the error of malformed JSON", &shown).await;
    bad_view(c, "s.step_voxels = -1", "step_voxels -1").await;
    bad_view(
        c,
        "s.gantry_deg = NaN",
        "state.gantry_deg: invalid type: null",
    )
    .await;
    bad_view(c, "s.dim = [1e6, 1e6]", "dim 1000000 x 1000000").await;
    bad_view(c, "s.devices = [7]", "7 is not a device").await;
    let n = frames(c).await;
    js(
        c,
        "drrView.state.gantry_deg = 45; drrView.request(); return true",
    )
    .await;
    let next = format!("return drrView.frames > {n} && drrView.header.gantry_deg === 45");
    wait_js(c, "a frame after the bad requests", &next).await;
}

/// A second tab has its own view, and goes on working once the first is closed. Returns the
/// first tab's console errors (its log goes with it).
async fn second_tab(c: &Client, url: &str) -> Vec<String> {
    let errors = console_errors(c).await;
    let first = c.window().await.unwrap();
    let second = c.new_window(true).await.unwrap();
    c.switch_to_window(second.handle).await.unwrap();
    c.goto(url).await.unwrap();
    let frame = "return window.drrView !== undefined && drrView.frames >= 1";
    wait_js(c, "the second tab's first frame", frame).await;
    let angle = text(c, "angle").await;
    assert!(
        angle.starts_with("gantry 0.0"),
        "the second tab took the first's view: {angle}"
    );
    let second = c.window().await.unwrap();
    c.switch_to_window(first).await.unwrap();
    c.close_window().await.unwrap();
    c.switch_to_window(second).await.unwrap();
    drag(c, -40.0, 20.0, 4, 30).await;
    let turned = "const h = drrView.header;
        return Math.abs(h.gantry_deg - 340) < 1e-6 && Math.abs(h.tilt_deg + 10) < 1e-6";
    wait_js(c, "the second tab turns after the first closed", turned).await;
    let (lo, hi, _, _) = canvas(c).await;
    assert!(hi - lo > 100, "the second tab's image is blank");
    errors
}

#[test]
fn viewer_in_a_browser() {
    if let Err(why) = browser_tools() {
        eprintln!("skipping the browser test of drr view: {why}");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let save_dir = dir.path().join("saves");
    std::fs::create_dir(&save_dir).unwrap();
    let mut viewer = start_viewer("64 64 40", "128 128", &save_dir);
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let (_driver, c) = start_browser(&dir.path().join("profile")).await;
        let first = first_image(&c, &viewer.url).await;
        drag_turns(&c, first).await;
        fps_moves(&c).await;
        slider_windows(&c).await;
        save_png(&c).await;
        save_scene(&c, dir.path()).await;
        bad_requests(&c).await;
        rebuilds(&c).await;
        let mut errors = second_tab(&c, &viewer.url).await;
        errors.extend(console_errors(&c).await);
        assert!(errors.is_empty(), "console errors: {errors:#?}");
        c.close().await.unwrap();
    });
    let running = viewer.process.0.try_wait().unwrap().is_none();
    let stderr = viewer.stderr.lock().unwrap().clone();
    assert!(running, "the server stopped: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

/// The load average, for the numbers beside it.
fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

/// "median M p90 P max X" of a `drrView.stats()` summary, in ms.
fn ms(v: &Value) -> String {
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    format!(
        "median {:.0} p90 {:.0} max {:.0}",
        f("median"),
        f("p90"),
        f("max")
    )
}

/// A drag and a spin as the page measures them; one paragraph of numbers.
async fn measure(c: &Client, url: &str) -> String {
    c.goto(url).await.unwrap();
    let first = "return window.drrView !== undefined && drrView.frames >= 1";
    wait_js(c, "the first frame", first).await;
    let load_before = load();
    // A drag of 180 moves of 2 px asked 16 ms apart (chromedriver may deliver them slower).
    js(c, "drrView.resetStats(); return true").await;
    let n0 = frames(c).await;
    let t0 = Instant::now();
    drag(c, 360.0, 0.0, 180, 16).await;
    let last = "return Math.abs(drrView.header.gantry_deg - 180) < 1e-6";
    wait_js(c, "the drag's last frame", last).await;
    let secs = t0.elapsed().as_secs_f64();
    let n = frames(c).await - n0;
    let dragged = js(c, "return drrView.stats()").await;
    // Spinning: each frame asks for the next, as fast as the renderer goes.
    js(c, "drrView.resetStats(); return true").await;
    click(c, "spin").await;
    tokio::time::sleep(Duration::from_secs(5)).await;
    let spun = js(c, "return drrView.stats()").await;
    click(c, "spin").await;
    format!(
        "  load average before {load_before}, after {}\n  \
         drag (180 moves in {secs:.1} s): {n} frames, {:.1} fps; input -> its frame ms {}; \
         oldest input a frame answers -> frame ms {}; engine frame ms {}; \
         input event -> the page's handler ms {}\n  \
         spin: {} fps over the last second; request -> frame ms {}; engine frame ms {}",
        load(),
        n as f64 / secs,
        ms(&dragged["latency_ms"]),
        ms(&dragged["lag_ms"]),
        ms(&dragged["frame_ms"]),
        ms(&dragged["handled_ms"]),
        spun["fps"],
        ms(&spun["latency_ms"]),
        ms(&spun["frame_ms"]),
    )
}

#[test]
#[ignore = "a measurement: run with --ignored --nocapture"]
fn viewer_measure() {
    if let Err(why) = browser_tools() {
        eprintln!("skipping: {why}");
        return;
    }
    for (phantom, dim) in [("64 64 40", "128 128"), ("256 256 160", "512 512")] {
        let dir = tempfile::tempdir().unwrap();
        let viewer = start_viewer(phantom, dim, dir.path());
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let numbers = runtime.block_on(async {
            let (_driver, c) = start_browser(&dir.path().join("profile")).await;
            let numbers = measure(&c, &viewer.url).await;
            c.close().await.unwrap();
            numbers
        });
        println!("drr view --phantom \"{phantom}\" --dim \"{dim}\":\n{numbers}");
    }
}
