//! Progress on the terminal: bars for reading, setup and views, and the note that kernels are
//! being built. Bars are drawn only when stderr is a terminal; notes are plain lines on stderr.

use std::collections::{HashMap, HashSet};
use std::io::IsTerminal;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use drr::engine::{BuildObserver, DeviceId};

/// Progress bars on stderr (none when stderr is not a terminal), one at a time: each start
/// draws a new bar, since a finished one draws no more. Clones share the bar.
#[derive(Clone)]
pub struct Bar(Arc<Mutex<indicatif::ProgressBar>>);

impl Bar {
    pub fn new() -> Bar {
        Bar(Arc::new(Mutex::new(indicatif::ProgressBar::hidden())))
    }

    fn with(&self, f: impl FnOnce(&indicatif::ProgressBar)) {
        if let Ok(bar) = self.0.lock() {
            f(&bar)
        }
    }

    fn begin(&self, what: &str, total: u64, template: &str) {
        if !std::io::stderr().is_terminal() {
            return;
        }
        let style = indicatif::ProgressStyle::with_template(template)
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> ");
        // Styled before it is drawn: a bar drawn first shows indicatif's default style.
        let bar = indicatif::ProgressBar::with_draw_target(
            Some(total),
            indicatif::ProgressDrawTarget::hidden(),
        )
        .with_style(style)
        .with_message(what.to_string());
        bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
        if let Ok(mut current) = self.0.lock() {
            current.finish_and_clear();
            *current = bar;
        }
    }

    /// A line on stderr that does not tear the bar.
    pub fn note(&self, line: &str) {
        self.with(|bar| bar.suspend(|| eprintln!("{line}")));
    }
}

impl drr::io::Progress for Bar {
    fn start(&self, what: &str, total: u64) {
        self.begin(what, total, "{msg} [{bar:40}] {pos}/{len} {eta}");
    }
    fn start_bytes(&self, what: &str, total_bytes: u64) {
        self.begin(
            what,
            total_bytes,
            "{msg} [{bar:40}] {binary_bytes}/{binary_total_bytes} {eta}",
        );
    }
    fn advance(&self, done: u64) {
        self.with(|bar| bar.set_position(done));
    }
    fn finish(&self) {
        self.with(|bar| bar.finish_and_clear());
    }
}

/// How long a program build runs before it is announced: a build PoCL has cached takes tens of
/// milliseconds, a cold one seconds.
const SLOW_BUILD: Duration = Duration::from_millis(250);

/// Announces "building kernels for cpu0 ..." once per device when a build runs longer than a
/// cached one would (the compiler's own output goes to `--verbose`).
pub struct BuildNotice {
    labels: Vec<String>,
    bar: Bar,
    state: Arc<Mutex<BuildState>>,
}

#[derive(Default)]
struct BuildState {
    /// Builds running: (device, program) -> the build's number.
    running: HashMap<(DeviceId, &'static str), u64>,
    next: u64,
    announced: HashSet<DeviceId>,
}

impl BuildNotice {
    /// `labels[d]`: what device `d` is called (`cpu0`).
    pub fn new(labels: Vec<String>, bar: Bar) -> Arc<BuildNotice> {
        Arc::new(BuildNotice {
            labels,
            bar,
            state: Arc::default(),
        })
    }

    /// The devices announced so far.
    pub fn announced(&self) -> usize {
        self.state.lock().map_or(0, |s| s.announced.len())
    }
}

impl BuildObserver for BuildNotice {
    fn started(&self, device: DeviceId, program: &'static str) {
        let Ok(mut s) = self.state.lock() else {
            return;
        };
        if s.announced.contains(&device) {
            return;
        }
        let id = s.next;
        s.next += 1;
        s.running.insert((device, program), id);
        drop(s);
        let state = self.state.clone();
        let bar = self.bar.clone();
        let label = self
            .labels
            .get(device.0)
            .cloned()
            .unwrap_or_else(|| format!("device {}", device.0));
        std::thread::spawn(move || {
            std::thread::sleep(SLOW_BUILD);
            let Ok(mut s) = state.lock() else {
                return;
            };
            if s.running.get(&(device, program)) == Some(&id) && s.announced.insert(device) {
                drop(s);
                bar.note(&format!(
                    "drr: building kernels for {label} ... (the OpenCL compiler caches them: \
                     later runs start at once)"
                ));
            }
        });
    }

    fn finished(&self, device: DeviceId, program: &'static str) {
        if let Ok(mut s) = self.state.lock() {
            s.running.remove(&(device, program));
        }
    }
}
