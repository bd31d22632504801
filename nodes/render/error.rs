//! The facade's error: one variant per layer, each keeping its source, and the one rule that
//! tells bad input from a failed run ([`DrrError::is_bad_input`]).
//!
//! Library errors name fields as the library spells them (`sad_mm`, `step_voxels`); an app that
//! took the value from its own option renames it ([`DrrError::field`],
//! [`DrrError::message_as`], [`DrrError::Usage`]), as the `drr` binary does for its flags.

use std::error::Error;
use std::fmt;
use std::path::PathBuf;

use drr_engine::{BackendError, GraphError, PlanError, RunError};

use crate::geometry::GeometryError;
use crate::io::ReadError;
use crate::output::OutputError;
use crate::physics::PhysicsError;
use crate::register::RegisterError;
use crate::scene::{MaskError, OptionsError, SceneError};
use crate::volume::VolumeError;

#[derive(Debug, thiserror::Error)]
pub enum DrrError {
    // Bad input: something the caller can fix.
    /// A graph file (its problems, each at `file:line:col`).
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// A volume file.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// A volume's grid, or a phantom's size.
    #[error(transparent)]
    Volume(#[from] VolumeError),
    /// A view's geometry.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// A scene file (each problem at `file:line:col`). Boxed, as [`DrrError::Mask`]: the two
    /// largest errors would make every `Result<_, DrrError>` carry their size.
    #[error(transparent)]
    Scene(Box<SceneError>),
    /// Render options that override a graph's (`step_voxels`, ...).
    #[error(transparent)]
    Options(#[from] OptionsError),
    /// A label mask.
    #[error(transparent)]
    Mask(Box<MaskError>),
    /// What [`crate::Setup`] or the renderer's callers asked for.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// A physics table or option.
    #[error(transparent)]
    Physics(#[from] PhysicsError),
    /// A registration (bad input or a failed render: see [`DrrError::is_bad_input`]).
    #[error(transparent)]
    Register(Box<RegisterError>),
    /// `DRR_FAULT` does not parse, or names a device that was not opened.
    #[error("{0}")]
    FaultSpec(String),
    /// An app's own option (a command-line flag) was refused. The library never returns this:
    /// apps built on it do, so one error type carries both; `cause` is the library's error the
    /// message was made from, if any (not a `source`: the message already says it, by the
    /// app's name for the field).
    #[error("{message}")]
    Usage {
        message: String,
        cause: Option<Box<DrrError>>,
    },

    // Either, by variant (see [`OutputError::is_bad_input`]).
    /// An image or file that could not be written.
    #[error(transparent)]
    Output(#[from] OutputError),

    // Failures while running.
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error(transparent)]
    Run(Box<RunError>),
    /// No OpenCL runtime or device could be opened.
    #[error(transparent)]
    Devices(BackendError),
    /// A file other than a volume, graph, scene or image (a trace, a report).
    #[error("{}: {source}", .path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Something the operating system would not give: a thread, a socket, a runtime.
    #[error("{what}: {source}")]
    System {
        what: String,
        source: std::io::Error,
    },
    /// The rendered image holds NaN or infinity (a line integral beyond `f32::MAX`, or a
    /// device that wrote garbage): never handed out as an image.
    #[error("the rendered image's pixel ({row}, {col}) is {value} (not finite)")]
    NonFinitePixel { row: usize, col: usize, value: f32 },
    /// The graph's output carried no image shape.
    #[error("the graph's output carries no image shape")]
    NoImage,
    /// Every device ran out of memory or was lost: what happened on each, with the bytes the
    /// plans needed.
    #[error("no device left to render on: {}", .0.join("; "))]
    NoDeviceLeft(Vec<String>),
    /// The MPI test hook (`DRR_MPI_FAULT=...,kind=fail`) failed this rank at `frame`.
    #[error("fault injected at frame {frame} (DRR_MPI_FAULT)")]
    InjectedFault { frame: u64 },
    /// MPI was initialised before (by this process's own code).
    #[error("MPI is already initialised in this process")]
    MpiInitialised,
    /// A caller's own error, passed back through the library (from a
    /// [`crate::Renderer::render_views`] callback, say): [`DrrError::other`].
    #[error(transparent)]
    Other(Box<dyn Error + Send + Sync>),
}

impl From<SceneError> for DrrError {
    fn from(e: SceneError) -> Self {
        DrrError::Scene(Box::new(e))
    }
}

impl From<MaskError> for DrrError {
    fn from(e: MaskError) -> Self {
        DrrError::Mask(Box::new(e))
    }
}

impl From<RunError> for DrrError {
    fn from(e: RunError) -> Self {
        DrrError::Run(Box::new(e))
    }
}

impl From<RegisterError> for DrrError {
    fn from(e: RegisterError) -> Self {
        DrrError::Register(Box::new(e))
    }
}

impl From<crate::output::WriteError> for DrrError {
    fn from(e: crate::output::WriteError) -> Self {
        DrrError::Output(OutputError::Write(e))
    }
}

/// What [`crate::Setup`] asked for that cannot be done. Fields as [`crate::Setup`] names them.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SetupError {
    #[error("max_detector {rows}x{cols} has no pixels")]
    NoPixels { rows: usize, cols: usize },
    #[error("weights: {weights} weights for {devices} devices")]
    Weights { weights: usize, devices: usize },
    /// A device selector (`devices`, or the graph's `placement.devices`) matches nothing.
    #[error("devices: no device matches {selector}; devices: {}", .devices.join(", "))]
    NoDevice {
        selector: String,
        /// Every device there is, as `label (name)`.
        devices: Vec<String>,
    },
    #[error("reshare: the bricks are not shared")]
    NotShared,
    #[error("max_batch: a batch of 0 views per frame")]
    NoBatch,
    /// A batch of views the renderer cannot take in one call or frame.
    #[error("views: {0}")]
    Batch(String),
}

impl SetupError {
    pub fn field(&self) -> &'static str {
        match self {
            SetupError::NoPixels { .. } => "max_detector",
            SetupError::Weights { .. } => "weights",
            SetupError::NoDevice { .. } => "devices",
            SetupError::NotShared => "share",
            SetupError::NoBatch => "max_batch",
            SetupError::Batch(_) => "views",
        }
    }
}

impl DrrError {
    /// A caller's own error, to return through a callback the library calls.
    pub fn other(e: impl Into<Box<dyn Error + Send + Sync>>) -> DrrError {
        DrrError::Other(e.into())
    }

    /// Bad input in an app's own option; the message names the option as the app does.
    pub fn usage(message: impl Into<String>) -> DrrError {
        DrrError::Usage {
            message: message.into(),
            cause: None,
        }
    }

    /// Whether the caller can fix it (a value, a file, an option: exit status 2 in the CLI)
    /// rather than a failure while running (exit status 1). The one place that decides it.
    pub fn is_bad_input(&self) -> bool {
        match self {
            DrrError::Graph(_)
            | DrrError::Read(_)
            | DrrError::Volume(_)
            | DrrError::Geometry(_)
            | DrrError::Scene(_)
            | DrrError::Options(_)
            | DrrError::Mask(_)
            | DrrError::Setup(_)
            | DrrError::Physics(_)
            | DrrError::FaultSpec(_)
            | DrrError::Usage { .. } => true,
            DrrError::Register(e) => match e.as_ref() {
                RegisterError::Render(e) => e.is_bad_input(),
                RegisterError::Renderer { .. } => false,
                _ => true,
            },
            DrrError::Output(e) => e.is_bad_input(),
            DrrError::Plan(_)
            | DrrError::Run(_)
            | DrrError::Devices(_)
            | DrrError::Io { .. }
            | DrrError::System { .. }
            | DrrError::NonFinitePixel { .. }
            | DrrError::NoImage
            | DrrError::NoDeviceLeft(_)
            | DrrError::InjectedFault { .. }
            | DrrError::MpiInitialised
            | DrrError::Other(_) => false,
        }
    }

    /// The field a bad value was found in, as the library names it (`sad_mm`,
    /// `detector_size_mm[0]`, `step_voxels`, `labels`), when the error is about one value.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            DrrError::Geometry(e) => e.field(),
            DrrError::Options(e) => e.field(),
            DrrError::Mask(e) => Some(e.field()),
            DrrError::Setup(e) => Some(e.field()),
            DrrError::Volume(VolumeError::Field { field, .. }) => Some(field),
            DrrError::Physics(PhysicsError::Field { field, .. }) => Some(field),
            _ => None,
        }
    }

    /// The message with `name` (an app's name for [`DrrError::field`], e.g. `--sad`) in the
    /// field's place: `--sad -1 must be positive and finite`.
    pub fn message_as(&self, name: &str) -> String {
        match self {
            DrrError::Geometry(e) => e.message_as(name),
            DrrError::Options(e) => e.message_as(name),
            DrrError::Mask(e) => e.message_as(name),
            DrrError::Volume(VolumeError::Field { message, .. })
            | DrrError::Physics(PhysicsError::Field { message, .. }) => {
                format!("{name}: {message}")
            }
            DrrError::Setup(SetupError::NoDevice { selector, devices }) => format!(
                "{name}: no device matches {selector}; devices: {}",
                devices.join(", ")
            ),
            e => format!("{name}: {e}"),
        }
    }
}

/// An error and its causes, wgpu style: the message, then `Caused by:` for each source whose
/// text the lines above do not already hold (most messages here say their cause inline).
pub struct Report<'a>(pub &'a (dyn Error + 'static));

impl fmt::Display for Report<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut shown = self.0.to_string();
        f.write_str(&shown)?;
        let mut next = self.0.source();
        while let Some(e) = next {
            let text = e.to_string();
            if !shown.contains(&text) {
                write!(f, "\n  Caused by: {}", text.replace('\n', "\n    "))?;
                shown.push_str(&text);
            }
            next = e.source();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `?` converts every layer's error into `DrrError` (issue 18's embedding example).
    #[test]
    fn question_mark_works_across_the_layers() {
        fn read(path: &std::path::Path) -> Result<crate::Volume, DrrError> {
            Ok(crate::io::read_volume(path, &crate::io::Quiet)?)
        }
        fn geometry() -> Result<(), DrrError> {
            let view = crate::ConeBeam {
                sad_mm: -1.0,
                ..Default::default()
            };
            view.validate()?;
            Ok(())
        }
        fn write(image: &crate::Image) -> Result<(), DrrError> {
            crate::output::write_image(std::path::Path::new("x.bmp"), image)?;
            Ok(())
        }
        let e = read(std::path::Path::new("/no/such/ct.nii")).unwrap_err();
        assert!(matches!(e, DrrError::Read(ReadError::Io { .. })), "{e:?}");
        assert!(e.is_bad_input());
        let e = geometry().unwrap_err();
        assert_eq!(e.field(), Some("sad_mm"));
        assert_eq!(
            e.message_as("--sad"),
            "--sad -1 must be positive and finite"
        );
        assert!(e.to_string().contains("sad_mm -1"), "{e}");
        let image = crate::Image {
            rows: 1,
            cols: 1,
            kind: crate::ImageKind::LineIntegral,
            window: None,
            data: vec![0.0],
        };
        let e = write(&image).unwrap_err();
        assert!(matches!(e, DrrError::Output(OutputError::Format { .. })));
        assert!(e.is_bad_input());
    }

    #[test]
    fn a_report_adds_only_causes_not_already_said() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        let e = DrrError::Io {
            path: "t.json".into(),
            source: io,
        };
        assert_eq!(Report(&e).to_string(), "t.json: gone");
        // A caller's error whose message leaves its cause out: the report adds it.
        #[derive(Debug, thiserror::Error)]
        #[error("the callback stopped")]
        struct Stopped(#[source] std::io::Error);
        let e = DrrError::other(Stopped(std::io::Error::other("disk full\nretry later")));
        assert_eq!(
            Report(&e).to_string(),
            "the callback stopped\n  Caused by: disk full\n    retry later"
        );
    }
}
