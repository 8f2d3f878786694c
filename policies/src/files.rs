//! Whole-file writes of checkpoints, metrics and datasets, over
//! [`codimad_sim::files::replace_file`], with errors that name the file.

use std::path::Path;

use serde::Serialize;

use crate::error::{io_err, PolicyError, PolicyResult};

/// Serialises `value` to `path` through a temp file and a rename.
pub(crate) fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> PolicyResult<()> {
    let text =
        serde_json::to_string_pretty(value).map_err(|e| PolicyError::Config(e.to_string()))?;
    write_atomic(path, |tmp| std::fs::write(tmp, &text).map_err(io_err(tmp)))
}

/// [`codimad_sim::files::replace_file`] with the error naming `path`.
pub(crate) fn write_atomic(
    path: &Path,
    write: impl FnOnce(&Path) -> PolicyResult<()>,
) -> PolicyResult<()> {
    codimad_sim::files::replace_file(path, |tmp| write(tmp).map_err(WriteError::Write)).map_err(
        |e| match e {
            WriteError::Write(e) => e,
            WriteError::Rename(e) => io_err(path)(e),
        },
    )
}

/// Saves a variable map to `path` whole.
pub(crate) fn save_vars(vm: &candle_nn::VarMap, path: &Path) -> PolicyResult<()> {
    write_atomic(path, |tmp| Ok(vm.save(tmp)?))
}

/// The two ways [`write_atomic`] fails.
enum WriteError {
    Write(PolicyError),
    Rename(std::io::Error),
}

impl From<std::io::Error> for WriteError {
    fn from(e: std::io::Error) -> Self {
        WriteError::Rename(e)
    }
}
