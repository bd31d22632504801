//! Why a physics table or option was refused: always names the file (or built-in table) and line,
//! or the option's field.

use std::path::Path;

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PhysicsError {
    /// A table's text: `origin` is a path or `builtin:<name>`, `line` counts from 1.
    #[error("{origin}:{line}: {message}")]
    Table {
        origin: String,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    /// An option out of range, named as the library spells it (`photons_per_pixel`).
    #[error("`{field}`: {message}")]
    Field {
        field: &'static str,
        message: String,
    },
    /// A graph that physics cannot be added to (see `graph::apply_physics`).
    #[error("{0}")]
    Graph(String),
}

impl PhysicsError {
    pub(crate) fn table(origin: &str, line: usize, message: impl Into<String>) -> PhysicsError {
        PhysicsError::Table {
            origin: origin.to_string(),
            line,
            message: message.into(),
        }
    }
    pub(crate) fn field(field: &'static str, message: impl Into<String>) -> PhysicsError {
        PhysicsError::Field {
            field,
            message: message.into(),
        }
    }
}

/// The text of a table file.
pub(crate) fn read_text(path: &Path) -> Result<String, PhysicsError> {
    std::fs::read_to_string(path).map_err(|e| PhysicsError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}
