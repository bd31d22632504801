//! nrrd reader (in progress on its own branch).

use std::path::Path;

use super::{Progress, ReadError};
use crate::volume::Volume;

pub fn read(path: &Path, _progress: &dyn Progress) -> Result<Volume, ReadError> {
    Err(ReadError::format(path, "nrrd reading is not available yet"))
}
