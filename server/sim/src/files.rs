//! Whole-file writes: a file is replaced at once or not at all.
//!
//! Checkpoints, datasets, figures and replays are written through a
//! temporary file beside the target, named by this process's id, then
//! renamed over it. A reader never sees a half-written file, a failed
//! write leaves no temporary file behind, and two processes writing the
//! same file never share a temporary file. No simulation here: the sim
//! crate is the one every writer depends on.

use std::path::{Path, PathBuf};

/// The temporary file [`replace_file`] writes `path` through:
/// `.NAME.PID.tmp` in the same folder (so the rename stays on one file system).
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// Replaces `path` with what `write` puts into the temporary file it is
/// given: renamed over `path` when `write` succeeds, removed when it or the
/// rename fails.
pub fn replace_file<E: From<std::io::Error>>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    let tmp = temp_path(path);
    let done = write(&tmp).and_then(|()| std::fs::rename(&tmp, path).map_err(E::from));
    if done.is_err() {
        // Best effort: the error to report is the write's or the rename's.
        let _ = std::fs::remove_file(&tmp);
    }
    done
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_is_replaced_whole_or_left_as_it_was() {
        let dir = std::env::temp_dir().join(format!("codimad-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.json");
        std::fs::write(&path, "old").unwrap();
        replace_file(&path, |tmp| std::fs::write(tmp, "new")).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new");
        // A write that fails after writing part: the old file stays, no temp file.
        let failed: std::io::Result<()> = replace_file(&path, |tmp| {
            std::fs::write(tmp, "half")?;
            Err(std::io::Error::other("disk full"))
        });
        assert_eq!(failed.unwrap_err().to_string(), "disk full");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new");
        assert!(!temp_path(&path).exists());
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("a.json")]);
        assert!(temp_path(&path)
            .to_string_lossy()
            .ends_with(&format!(".a.json.{}.tmp", std::process::id())));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
