//! Replay files: whole episodes saved by `codimad eval` and `codimad record`
//! (`--save-episodes DIR`) and played back by the page from the folder
//! given to `codimad serve --replays DIR`.
//!
//! A replay is JSON lines, gzip-compressed when the name ends in `.gz`:
//! line 1 is a [`ReplayHeader`], every further line a [`ReplayFrame`]
//! (the state after reset, then after every step). `docs/viewer.md`
//! documents every field.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use codimad_sim::EpisodeInfo;
use serde::{Deserialize, Serialize};

use super::frame::{ObsGrids, Scene, State};

/// The `format` field of every replay header.
pub const REPLAY_FORMAT: &str = "codimad-replay";
/// The version of the format written here.
pub const REPLAY_VERSION: u32 = 1;
/// The suffix of the files the CLI writes.
pub const REPLAY_SUFFIX: &str = ".replay.jsonl.gz";
/// Most replays listed from one folder.
pub const MAX_LISTED: usize = 2000;

/// Line 1 of a replay file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayHeader {
    /// Always [`REPLAY_FORMAT`].
    pub format: String,
    /// [`REPLAY_VERSION`] of the writer.
    pub version: u32,
    /// What wrote it, e.g. `codimad eval`.
    pub source: String,
    /// The policy, as given on the command line (`oracle:PATH`, `scripted`, ...).
    pub policy: String,
    /// Frames that follow (steps + 1).
    pub frames: usize,
    /// The episode's final info.
    pub summary: EpisodeInfo,
    /// The fixed part of the episode.
    pub scene: Scene,
}

/// Every line after the first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayFrame {
    /// The state.
    pub state: State,
    /// The grids of every robot (`robots` = 0..N), when they were saved.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs: Option<ObsGrids>,
}

/// One file of a replay folder, as `GET /v1/replays` lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayEntry {
    /// File name (use it in `GET /v1/replays/{name}`).
    pub name: String,
    /// File size.
    pub bytes: u64,
    /// `task` of the scene.
    pub task: String,
    /// The policy.
    pub policy: String,
    /// What wrote it.
    pub source: String,
    /// Seed of the episode.
    pub seed: u64,
    /// Frames in the file.
    pub frames: usize,
    /// The episode's final info.
    pub summary: EpisodeInfo,
}

/// Whether `name` may name a replay: `[A-Za-z0-9][A-Za-z0-9._-]*` ending
/// in `.jsonl` or `.jsonl.gz`, at most 200 bytes (no separators, no
/// hidden files, so it cannot leave the folder).
pub fn valid_name(name: &str) -> bool {
    let ok_chars = name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'.' || b == b'_' || b == b'-');
    ok_chars
        && name.len() <= 200
        && name
            .as_bytes()
            .first()
            .is_some_and(u8::is_ascii_alphanumeric)
        && !name.contains("..")
        && (name.ends_with(".jsonl") || name.ends_with(".jsonl.gz"))
}

fn is_gzip(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "gz")
}

fn reader(path: &Path) -> std::io::Result<Box<dyn BufRead>> {
    let f = std::fs::File::open(path)?;
    Ok(if is_gzip(path) {
        Box::new(BufReader::new(flate2::read::GzDecoder::new(f)))
    } else {
        Box::new(BufReader::new(f))
    })
}

fn invalid(path: &Path, what: impl std::fmt::Display) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::InvalidData,
        format!("{}: {what}", path.display()),
    )
}

fn parse_header(path: &Path, line: &str) -> std::io::Result<ReplayHeader> {
    let h: ReplayHeader =
        serde_json::from_str(line).map_err(|e| invalid(path, format!("bad header: {e}")))?;
    if h.format != REPLAY_FORMAT {
        return Err(invalid(path, format!("not a {REPLAY_FORMAT} file")));
    }
    Ok(h)
}

/// Reads line 1 of a replay.
pub fn read_header(path: &Path) -> std::io::Result<ReplayHeader> {
    let mut line = String::new();
    reader(path)?.read_line(&mut line)?;
    parse_header(path, &line)
}

/// Reads a whole replay.
pub fn read(path: &Path) -> std::io::Result<(ReplayHeader, Vec<ReplayFrame>)> {
    let mut lines = reader(path)?.lines();
    let first = lines.next().ok_or_else(|| invalid(path, "empty file"))??;
    let header = parse_header(path, &first)?;
    let mut frames = Vec::with_capacity(header.frames);
    for (k, line) in lines.enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        frames.push(
            serde_json::from_str(&line)
                .map_err(|e| invalid(path, format!("line {}: {e}", k + 2)))?,
        );
    }
    Ok((header, frames))
}

/// Writes a replay (gzip when `path` ends in `.gz`) through a temporary
/// file ([`codimad_sim::files::replace_file`]), so a reader never sees half
/// a file.
pub fn write(path: &Path, header: &ReplayHeader, frames: &[ReplayFrame]) -> std::io::Result<()> {
    codimad_sim::files::replace_file(path, |tmp| {
        let f = std::io::BufWriter::new(std::fs::File::create(tmp)?);
        let lines = |out: &mut dyn Write| -> std::io::Result<()> {
            put_line(out, header)?;
            for fr in frames {
                put_line(out, fr)?;
            }
            Ok(())
        };
        let f = if is_gzip(path) {
            let mut enc = flate2::write::GzEncoder::new(f, flate2::Compression::default());
            lines(&mut enc)?;
            enc.finish()?
        } else {
            let mut f = f;
            lines(&mut f)?;
            f
        };
        f.into_inner().map_err(|e| e.into_error())?;
        Ok(())
    })
}

fn put_line<T: Serialize>(out: &mut dyn Write, v: &T) -> std::io::Result<()> {
    // One write per line: the gzip encoder is slow on many small writes.
    let mut buf = serde_json::to_vec(v).map_err(std::io::Error::other)?;
    buf.push(b'\n');
    out.write_all(&buf)
}

/// The replays of a folder (not recursive), sorted by name; files that are
/// not readable replays are skipped.
pub fn list(dir: &Path) -> std::io::Result<Vec<ReplayEntry>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        if !valid_name(&name) || !e.file_type()?.is_file() {
            continue;
        }
        let path = e.path();
        match read_header(&path) {
            Ok(h) => out.push(ReplayEntry {
                bytes: e.metadata()?.len(),
                name,
                task: match h.scene.task {
                    super::frame::TaskScene::Coverage { .. } => "coverage",
                    super::frame::TaskScene::Pursuit { .. } => "pursuit",
                    super::frame::TaskScene::Box { .. } => "box",
                }
                .to_string(),
                policy: h.policy,
                source: h.source,
                seed: h.scene.seed,
                frames: h.frames,
                summary: h.summary,
            }),
            Err(err) => tracing::debug!("skipping {}: {err}", path.display()),
        }
        if out.len() >= MAX_LISTED {
            break;
        }
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// The bytes of a replay as stored, and whether they are gzip.
pub fn raw(path: &Path) -> std::io::Result<(Vec<u8>, bool)> {
    Ok((std::fs::read(path)?, is_gzip(path)))
}

/// Decompresses a gzip body (for clients that do not accept gzip).
pub fn gunzip(bytes: &[u8]) -> std::io::Result<Vec<u8>> {
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(bytes).read_to_end(&mut out)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names() {
        for ok in [
            "a.jsonl",
            "pursuit-oracle-seed3.replay.jsonl.gz",
            "A_1.jsonl.gz",
        ] {
            assert!(valid_name(ok), "{ok}");
        }
        for bad in [
            "",
            ".hidden.jsonl",
            "../x.jsonl",
            "a/b.jsonl",
            "a..jsonl",
            "x.json",
            "x.jsonl.gz.tmp",
            "x y.jsonl",
            "%2e%2e.jsonl",
        ] {
            assert!(!valid_name(bad), "{bad}");
        }
    }
}
