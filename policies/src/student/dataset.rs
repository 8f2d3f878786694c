//! Stage 2: the oracle dataset. `record` rolls the frozen oracle out
//! deterministically and keeps (student observation, oracle action, done)
//! of the episodes that succeed without collision; `record_scripted` does
//! the same with the sim's scripted team as the teacher; `Dataset::load`
//! reads either. With a [`Driver`] (DAgger), a policy steers the envs and
//! the teacher only labels the states it drives into; with
//! [`Recording::append`] a recording adds its episodes to an existing
//! dataset (DAgger's aggregation), each addition listed in the manifest's
//! `parts`.
//!
//! Format (`docs/dataset.md`): a folder with `manifest.json` and safetensors
//! shards. Rows are robot-steps, grouped by sequence (one robot of one kept
//! episode), in time order. The manifest is the commit point: shards of a
//! new recording get fresh names, the manifest is replaced atomically, and
//! only then are the old shards removed, so a recorder killed at any moment
//! leaves the previous dataset or the complete new one.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use codimad_sim::{EnvConfig, EpisodeInfo, ScriptedTeam, View, ViewSet, CELLS, GRID};
use serde::{Deserialize, Serialize};

use codimad_client::EnvBatch;

use crate::envs::{clip_norm, local_env, scripted_commands, ClientEnv, LocalEnv, WorkerEnv};
use crate::error::{io_err, PolicyError, PolicyResult};
use crate::eval::Controller;
use crate::files::{write_atomic, write_json_atomic};
use crate::mappo::model::MappoModel;

/// Dataset format tag.
pub const FORMAT: &str = "codimad-dataset-v1";

/// One shard file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// File name inside the dataset folder.
    pub file: String,
    /// Kept episodes in the shard.
    pub episodes: usize,
    /// Rows (robot-steps).
    pub rows: usize,
}

/// Per-dimension action statistics over the kept rows (z-scoring).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionStats {
    /// Mean of `[vx, vy]`.
    pub mean: [f32; 2],
    /// Standard deviation of `[vx, vy]` (floored at 1e-3).
    pub std: [f32; 2],
}

/// `manifest.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// Task name.
    pub task: String,
    /// The env config the oracle ran on.
    pub env: EnvConfig,
    /// Oracle checkpoint folder as given, or `scripted` for a recording of
    /// the scripted team ([`record_scripted`]).
    pub oracle: String,
    /// FNV-1a 64 hash of the oracle's `actor.safetensors` (hex), or
    /// `scripted`.
    pub oracle_hash: String,
    /// Episodes rolled out.
    pub episodes_run: usize,
    /// Episodes kept (by the paper's filter: successful and without a
    /// collision; see [`Keep`] and [`Manifest::parts`]).
    pub episodes_kept: usize,
    /// Episodes dropped because they failed.
    pub discarded_failed: usize,
    /// Successful episodes dropped because they had a collision (with
    /// [`Keep::CutAtCollision`]: because their collision came too early).
    pub discarded_collision: usize,
    /// The filter.
    #[serde(default)]
    pub keep: Keep,
    /// Successful episodes kept cut before their first collision (counted in
    /// `episodes_kept`).
    #[serde(default)]
    pub kept_cut: usize,
    /// Team size N.
    pub n_robots: usize,
    /// Total rows.
    pub rows: usize,
    /// Shards in order.
    pub shards: Vec<ShardInfo>,
    /// Action statistics of the kept rows.
    pub action_stats: ActionStats,
    /// First episode seed (of the first part).
    pub seed: u64,
    /// The recordings this dataset was made of, in order: one for a plain
    /// recording, one more for each [`Recording::append`]. The totals above
    /// are over all of them; `keep` and `seed` are the first one's. Empty in
    /// datasets written before parts existed (one part, the totals).
    #[serde(default)]
    pub parts: Vec<Part>,
}

/// One recording of a dataset ([`Manifest::parts`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Part {
    /// Who steered the envs: [`TEACHER_DRIVES`], or the driver's name
    /// (`KIND:PATH` of a policy; DAgger).
    pub driver: String,
    /// The filter.
    pub keep: Keep,
    /// First episode seed.
    pub seed: u64,
    /// Episodes rolled out.
    pub episodes_run: usize,
    /// Episodes kept.
    pub episodes_kept: usize,
    /// Rows kept.
    pub rows: usize,
}

/// [`Part::driver`] of a recording in which the teacher steers (the paper's).
pub const TEACHER_DRIVES: &str = "teacher";

/// Which oracle episodes the recorder keeps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Keep {
    /// The paper's filter: successful episodes without any collision.
    #[default]
    Clean,
    /// Also successful episodes with collisions, cut before the step whose
    /// action led to the first one (at least [`MIN_CUT_ROWS`] steps kept).
    CutAtCollision,
    /// Every episode in full, failed or colliding: DAgger's rule, where a
    /// [`Driver`] steers and the teacher labels every state it visits. (With
    /// the teacher steering it would teach its failures.)
    All,
}

impl Keep {
    /// What the filter keeps of an episode: `None` nothing, `Some(None)`
    /// all of it, `Some(Some(k))` its first `k` rows. `first_collision` is
    /// the row whose action led to the episode's first collision.
    pub fn rows(
        self,
        success: bool,
        collisions: u32,
        first_collision: Option<usize>,
    ) -> Option<Option<usize>> {
        match (success, collisions, self, first_collision) {
            (_, _, Keep::All, _) => Some(None),
            (false, _, _, _) => None,
            (true, 0, _, _) => Some(None),
            (true, _, Keep::CutAtCollision, Some(k)) if k >= MIN_CUT_ROWS => Some(Some(k)),
            _ => None,
        }
    }
}

impl std::str::FromStr for Keep {
    type Err = crate::PolicyError;
    fn from_str(s: &str) -> Result<Self, crate::PolicyError> {
        match s {
            "clean" => Ok(Self::Clean),
            "cut-at-collision" => Ok(Self::CutAtCollision),
            "all" => Ok(Self::All),
            o => Err(PolicyError::Config(format!(
                "unknown filter `{o}` (clean, cut-at-collision, all)"
            ))),
        }
    }
}

/// The shortest prefix [`Keep::CutAtCollision`] keeps of an episode.
pub const MIN_CUT_ROWS: usize = 10;

/// FNV-1a 64 of a file (an identity check, not a cryptographic hash).
pub fn file_hash(path: &Path) -> PolicyResult<String> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    Ok(format!("{h:016x}"))
}

/// One kept episode: per robot, its steps.
struct Episode {
    /// `[N][T][4 * CELLS]`
    obs: Vec<Vec<Vec<f32>>>,
    /// `[N][T][2]`
    act: Vec<Vec<[f32; 2]>>,
}

fn write_shard(dir: &Path, name: &str, eps: &[Episode], first_seq: u32) -> PolicyResult<ShardInfo> {
    let rows: usize = eps
        .iter()
        .map(|e| e.act.iter().map(Vec::len).sum::<usize>())
        .sum();
    let mut obs = Vec::with_capacity(rows * 4 * CELLS);
    let mut act = Vec::with_capacity(rows * 2);
    let (mut done, mut seq, mut t, mut robot) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut s = first_seq;
    for e in eps {
        for (r, (o, a)) in e.obs.iter().zip(&e.act).enumerate() {
            for (k, (ok, ak)) in o.iter().zip(a).enumerate() {
                obs.extend_from_slice(ok);
                act.extend_from_slice(ak);
                done.push((k + 1 == a.len()) as u8);
                seq.push(s);
                t.push(k as u32);
                robot.push(r as u8);
            }
            s += 1;
        }
    }
    let dev = Device::Cpu;
    let mut map = HashMap::new();
    map.insert(
        "obs".to_string(),
        Tensor::from_vec(obs, (rows, 4, GRID, GRID), &dev)?.to_dtype(DType::F16)?,
    );
    map.insert(
        "action".to_string(),
        Tensor::from_vec(act, (rows, 2), &dev)?,
    );
    map.insert("done".to_string(), Tensor::from_vec(done, rows, &dev)?);
    map.insert("seq".to_string(), Tensor::from_vec(seq, rows, &dev)?);
    map.insert("t".to_string(), Tensor::from_vec(t, rows, &dev)?);
    map.insert("robot".to_string(), Tensor::from_vec(robot, rows, &dev)?);
    write_atomic(&dir.join(name), |tmp| {
        Ok(candle_core::safetensors::save(&map, tmp)?)
    })?;
    Ok(ShardInfo {
        file: name.to_string(),
        episodes: eps.len(),
        rows,
    })
}

/// The config a dataset of `oracle_env`'s oracle is recorded on: the
/// oracle's own, with the student's `sensing_radius` set to `sensing_radius`
/// or, when `None`, to the task's default (`EnvConfig::new`: 96 on pursuit
/// and box, 48 on coverage). The oracle's inputs do not depend on
/// `sensing_radius` (`server/sim/tests/views.rs`), so the oracle acts exactly
/// as it was trained, whatever radius it was trained at.
pub fn student_env(oracle_env: &EnvConfig, sensing_radius: Option<f32>) -> PolicyResult<EnvConfig> {
    let mut env = oracle_env.clone();
    env.common.sensing_radius =
        sensing_radius.unwrap_or(EnvConfig::new(oracle_env.kind()).common.sensing_radius);
    env.validate()?;
    Ok(env)
}

/// Whether `env` differs from `oracle_env` in nothing but the student's sensing radius.
fn same_but_sensing(env: &EnvConfig, oracle_env: &EnvConfig) -> bool {
    let mut e = env.clone();
    e.common.sensing_radius = oracle_env.common.sensing_radius;
    &e == oracle_env
}

/// Records `run.episodes` deterministic oracle episodes (seeds `run.seed +
/// i`, in rounds of `run.num_envs`) into `out`, keeping those `run.keep`
/// keeps, with the student view at `sensing_radius` (default: the task's,
/// [`student_env`]); with a `driver`, the driver steers and the oracle
/// labels. `progress(done, kept)` is called after every finished episode.
pub fn record(
    oracle_dir: &Path,
    sensing_radius: Option<f32>,
    run: &Recording,
    driver: Option<Driver<'_>>,
    out: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> PolicyResult<Manifest> {
    let (model, meta) = MappoModel::load(oracle_dir)?;
    let m = run.num_envs.min(run.episodes).max(1);
    let env_cfg = student_env(&meta.env, sensing_radius)?;
    let views = record_views(&model).union(driver_views(&driver));
    let mut env = local_env(env_cfg.clone(), m, run.seed, views)?;
    record_on(&mut env, &env_cfg, oracle_dir, run, driver, out, progress)
}

/// The views a recording batch must render for the oracle in `model`.
pub fn record_views(model: &MappoModel) -> ViewSet {
    model.layout.views().union(ViewSet::of(&[View::Student]))
}

/// The views a driver needs (none without one).
pub fn driver_views(driver: &Option<Driver<'_>>) -> ViewSet {
    driver
        .as_ref()
        .map_or(ViewSet::of(&[]), |d| d.controller.views())
}

/// [`record`] on a given batch (in-process or remote, SameStep autoreset,
/// rendering [`record_views`] of the oracle and [`driver_views`]) that runs
/// `env_cfg`: the oracle's config, or [`student_env`] of it. The manifest
/// stores `env_cfg`, and the students are evaluated on it.
pub fn record_on(
    env: &mut WorkerEnv<'_>,
    env_cfg: &EnvConfig,
    oracle_dir: &Path,
    run: &Recording,
    mut driver: Option<Driver<'_>>,
    out: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> PolicyResult<Manifest> {
    let (model, meta) = MappoModel::load(oracle_dir)?;
    if !same_but_sensing(env_cfg, &meta.env) {
        return Err(PolicyError::Config(
            "the recording config differs from the oracle's in more than common.sensing_radius"
                .into(),
        ));
    }
    let vmax = meta.env.common.max_speed;
    let rows = env.num_envs() * env.n_robots();
    let teacher = Teacher {
        name: oracle_dir.display().to_string(),
        hash: file_hash(&oracle_dir.join("actor.safetensors"))?,
    };
    let mut rec = Recorder::open(out, env.n_robots(), run, &driver, &teacher, env_cfg)?;
    run_rounds(env, &mut rec, run, &mut driver, progress, || {
        let mut actor = OracleActor::new(&model, vmax, rows)?;
        Ok(move |env: &WorkerEnv<'_>| actor.act(env))
    })?;
    commit(rec, &teacher, env_cfg, out)
}

/// The name [`record_scripted`] gives its teacher in the manifest (as
/// `oracle` and `oracle_hash`).
pub const SCRIPTED_TEACHER: &str = "scripted";

/// Records `run.episodes` episodes of the task's scripted team `team`
/// (`codimad_sim::ScriptedTeam`: greedy frontier coverage, encirclement,
/// get-behind-and-push; it reads the privileged simulation state) on an
/// in-process batch of `env_cfg`, keeping them as [`record_on`] keeps the
/// oracle's (with a `driver`, the driver steers and the team labels). The
/// actions are its commands norm-clipped to `max_speed`, as the env
/// executes them; the manifest names the teacher [`SCRIPTED_TEACHER`], or
/// `scripted:clearance=C` for a clearance other than the default.
pub fn record_scripted(
    team: ScriptedTeam,
    env_cfg: &EnvConfig,
    run: &Recording,
    mut driver: Option<Driver<'_>>,
    out: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> PolicyResult<Manifest> {
    let m = run.num_envs.min(run.episodes).max(1);
    let views = ViewSet::of(&[View::Student]).union(driver_views(&driver));
    let mut env = local_env(env_cfg.clone(), m, run.seed, views)?;
    let name = if team == ScriptedTeam::default() {
        SCRIPTED_TEACHER.to_string()
    } else {
        format!("{SCRIPTED_TEACHER}:clearance={}", team.clearance())
    };
    let teacher = Teacher {
        name: name.clone(),
        hash: name,
    };
    let mut rec = Recorder::open(out, env.n_robots(), run, &driver, &teacher, env_cfg)?;
    run_rounds(&mut env, &mut rec, run, &mut driver, progress, || {
        Ok(|env: &LocalEnv| scripted_commands(env, team))
    })?;
    commit(rec, &teacher, env_cfg, out)
}

/// What a recording runs: which episodes it keeps, how many it rolls out
/// (seeds `seed + i`, in rounds of `num_envs`), how many kept ones go in a
/// shard file, and whether it adds to the dataset already in its folder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recording {
    /// The filter.
    pub keep: Keep,
    /// Episodes rolled out.
    pub episodes: usize,
    /// First episode seed.
    pub seed: u64,
    /// Envs rolled out together.
    pub num_envs: usize,
    /// Kept episodes per shard file.
    pub episodes_per_shard: usize,
    /// Add the kept episodes to the dataset already in the output folder
    /// (same teacher, same config) instead of replacing it: DAgger's
    /// aggregation. Without a dataset there, a new one is written.
    pub append: bool,
}

impl Recording {
    /// `episodes` from `seed` kept by `keep`, 32 envs at a time, 50 kept
    /// episodes per shard, into a new dataset.
    pub fn new(keep: Keep, episodes: usize, seed: u64) -> Self {
        Self {
            keep,
            episodes,
            seed,
            num_envs: 32,
            episodes_per_shard: 50,
            append: false,
        }
    }
}

/// A policy that steers the envs while the teacher labels (DAgger): the
/// recorded actions are the teacher's for the states the driver visits.
pub struct Driver<'a> {
    /// The policy (it must be trained on the recording's config).
    pub controller: &'a mut dyn Controller,
    /// Its name in the manifest's [`Part::driver`] (`KIND:PATH`).
    pub name: String,
}

/// Who the recorded actions come from, as the manifest names it.
struct Teacher {
    /// The oracle's checkpoint folder as given, or [`SCRIPTED_TEACHER`].
    name: String,
    /// [`file_hash`] of the oracle's actor, or [`SCRIPTED_TEACHER`].
    hash: String,
}

/// A batch the recorder can hand to a [`Driver`] (which acts on any
/// [`WorkerEnv`]).
trait AsWorker {
    fn as_worker(&self) -> &WorkerEnv<'_>;
}

impl AsWorker for WorkerEnv<'_> {
    fn as_worker(&self) -> &WorkerEnv<'_> {
        self
    }
}

impl AsWorker for LocalEnv {
    fn as_worker(&self) -> &WorkerEnv<'_> {
        self
    }
}

/// The rounds of a recording on `env` into `rec`: the batch reset with
/// consecutive seeds, round after round, until `run.episodes` episodes have
/// ended; `actor()` gives the teacher of one round (a fresh memory for the
/// freshly reset batch); a `driver` steers instead of the teacher.
fn run_rounds<B, A>(
    env: &mut ClientEnv<B>,
    rec: &mut Recorder<'_>,
    run: &Recording,
    driver: &mut Option<Driver<'_>>,
    progress: &mut dyn FnMut(usize, usize),
    mut actor: impl FnMut() -> PolicyResult<A>,
) -> PolicyResult<()>
where
    B: EnvBatch + ?Sized,
    ClientEnv<B>: AsWorker,
    A: FnMut(&ClientEnv<B>) -> PolicyResult<Vec<f32>>,
{
    let m = env.num_envs();
    let mut round = 0u64;
    while rec.part.episodes_run < run.episodes {
        let this = m.min(run.episodes - rec.part.episodes_run);
        env.reset(run.seed.wrapping_add(round * m as u64))?;
        for (ep, info, clean_rows) in roll_round(env, this, &mut actor()?, driver)? {
            rec.add(ep, info, clean_rows)?;
            progress(rec.part.episodes_run, rec.part.episodes_kept);
        }
        round += 1;
    }
    Ok(())
}

/// Writes the recorder's last shard and the manifest (the commit point),
/// then removes what an old manifest listed (and orphans).
fn commit(
    rec: Recorder<'_>,
    teacher: &Teacher,
    env_cfg: &EnvConfig,
    out: &Path,
) -> PolicyResult<Manifest> {
    let manifest = rec.finish(teacher, env_cfg)?;
    write_json_atomic(&out.join("manifest.json"), &manifest)?;
    let listed: Vec<&str> = manifest.shards.iter().map(|s| s.file.as_str()).collect();
    if let Ok(rd) = std::fs::read_dir(out) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("shard-") && !listed.contains(&name.as_str()) {
                std::fs::remove_file(e.path()).ok();
            }
        }
    }
    Ok(manifest)
}

/// The oracle's recurrent actor over one round of a freshly reset batch:
/// its Gaussian mean, norm-clipped as the env does.
struct OracleActor<'m> {
    model: &'m MappoModel,
    vmax: f32,
    h: Tensor,
    obs: Vec<f32>,
}

impl<'m> OracleActor<'m> {
    fn new(model: &'m MappoModel, vmax: f32, rows: usize) -> PolicyResult<Self> {
        Ok(Self {
            model,
            vmax,
            h: Tensor::zeros((rows, model.actor.hidden()), DType::F32, &Device::Cpu)?,
            obs: Vec::new(),
        })
    }

    /// The commands for the batch's current views; the memory of every
    /// env whose episode ended at the last step starts again from zero.
    fn act(&mut self, env: &WorkerEnv<'_>) -> PolicyResult<Vec<f32>> {
        let (m, n) = (env.num_envs(), env.n_robots());
        let dev = Device::Cpu;
        // (no flags before the first step of a round; the memory is zero then)
        let mask: Vec<f32> = (0..m * n)
            .map(|i| if env.ended(i / n) { 0.0 } else { 1.0 })
            .collect();
        let layout = self.model.layout;
        layout.assemble(env, &mut self.obs);
        let x = Tensor::from_slice(&self.obs, (m * n, layout.channels(), GRID, GRID), &dev)?;
        let mk = Tensor::from_slice(&mask, (m * n, 1), &dev)?;
        let (mean, h) = self.model.actor.step(&x, &self.h, &mk)?;
        self.h = h;
        Ok(executed(&mean.flatten_all()?.to_vec1::<f32>()?, self.vmax))
    }
}

/// One round on a freshly reset batch: `act` labels (and, without a
/// `driver`, drives) every env until each of the first `this` has ended its
/// episode. Returns those episodes with their infos and the rows before
/// each one's first collision.
fn roll_round<B>(
    env: &mut ClientEnv<B>,
    this: usize,
    act: &mut dyn FnMut(&ClientEnv<B>) -> PolicyResult<Vec<f32>>,
    driver: &mut Option<Driver<'_>>,
) -> PolicyResult<Vec<(Episode, EpisodeInfo, Option<usize>)>>
where
    B: EnvBatch + ?Sized,
    ClientEnv<B>: AsWorker,
{
    let (m, n) = (env.num_envs(), env.n_robots());
    let mut cur: Vec<Episode> = (0..m)
        .map(|_| Episode {
            obs: vec![Vec::new(); n],
            act: vec![Vec::new(); n],
        })
        .collect();
    let mut finished: Vec<Option<EpisodeInfo>> = vec![None; m];
    // Rows before the first collision of each env's episode.
    let mut clean_rows: Vec<Option<usize>> = vec![None; m];
    // Robots whose episode has just started (for the driver's memory).
    let mut reset = vec![true; m * n];
    while finished[..this].iter().any(Option::is_none) {
        let a = act(env)?;
        let steered = match driver.as_mut() {
            Some(d) => Some(d.controller.act(env.as_worker(), &reset)?),
            None => None,
        };
        let exec = steered.as_deref().unwrap_or(&a);
        let student = env.view(View::Student);
        if student.len() != m * n * 4 * CELLS || a.len() != m * n * 2 || exec.len() != a.len() {
            return Err(PolicyError::Env(format!(
                "{} student-view values, {} labels and {} commands for {m} envs of {n} robots",
                student.len(),
                a.len(),
                exec.len()
            )));
        }
        for e in (0..this).filter(|&e| finished[e].is_none()) {
            for r in 0..n {
                let i = e * n + r;
                cur[e].obs[r].push(student[i * 4 * CELLS..(i + 1) * 4 * CELLS].to_vec());
                cur[e].act[r].push([a[2 * i], a[2 * i + 1]]);
            }
        }
        env.step(exec)?;
        for e in 0..m {
            reset[e * n..(e + 1) * n].fill(env.ended(e));
        }
        for e in 0..this {
            if finished[e].is_none() {
                if clean_rows[e].is_none() && env.collisions().get(e).is_some_and(|&c| c > 0) {
                    // The row just pushed holds the action that collided.
                    clean_rows[e] = Some(cur[e].act[0].len() - 1);
                }
                finished[e] = env.final_info().get(e).copied().flatten();
            }
        }
    }
    cur.into_iter()
        .zip(finished)
        .zip(clean_rows)
        .take(this)
        .map(|((ep, info), clean)| {
            let info = info.ok_or_else(|| PolicyError::Env("episode without final info".into()))?;
            Ok((ep, info, clean))
        })
        .collect()
}

/// The executed commands of unit-scale means: in arena units, norm-clipped
/// to `vmax` as the env does.
fn executed(mean: &[f32], vmax: f32) -> Vec<f32> {
    clip_norm(mean.iter().map(|u| u * vmax).collect(), vmax)
}

/// The recording's bookkeeping: what was kept and why not, the action
/// statistics, and the shards written so far (with
/// [`Recording::append`], those of the dataset it adds to).
struct Recorder<'a> {
    out: &'a Path,
    n: usize,
    per_shard: usize,
    /// Names the shard files of this recording.
    tag: String,
    shards: Vec<ShardInfo>,
    pending: Vec<Episode>,
    seq: u32,
    run: usize,
    kept: usize,
    kept_cut: usize,
    failed: usize,
    collided: usize,
    sum: [f64; 2],
    sq: [f64; 2],
    count: f64,
    /// The parts before this recording (the dataset it adds to).
    parts: Vec<Part>,
    /// This recording: its filter, seed and counts.
    part: Part,
}

impl<'a> Recorder<'a> {
    /// A recorder for `run` into `out`: empty, or with `run.append` and a
    /// dataset in `out`, holding that dataset, which must have the same
    /// teacher, config and team size.
    fn open(
        out: &'a Path,
        n: usize,
        run: &Recording,
        driver: &Option<Driver<'_>>,
        teacher: &Teacher,
        env_cfg: &EnvConfig,
    ) -> PolicyResult<Self> {
        std::fs::create_dir_all(out).map_err(io_err(out))?;
        let tag = format!(
            "{:x}",
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos())
                .unwrap_or(0)
        );
        let part = Part {
            driver: driver
                .as_ref()
                .map_or(TEACHER_DRIVES.to_string(), |d| d.name.clone()),
            keep: run.keep,
            seed: run.seed,
            episodes_run: 0,
            episodes_kept: 0,
            rows: 0,
        };
        let mut rec = Self {
            out,
            n,
            per_shard: run.episodes_per_shard.max(1),
            tag,
            shards: Vec::new(),
            pending: Vec::new(),
            seq: 0,
            run: 0,
            kept: 0,
            kept_cut: 0,
            failed: 0,
            collided: 0,
            sum: [0.0; 2],
            sq: [0.0; 2],
            count: 0.0,
            parts: Vec::new(),
            part,
        };
        let mp = out.join("manifest.json");
        if run.append && mp.exists() {
            rec.continue_from(&Dataset::read_manifest(&mp)?, teacher, env_cfg)?;
        }
        Ok(rec)
    }

    /// Takes over the counts, shards and statistics of the dataset `old`
    /// adds to, refusing one of another teacher, config or team size.
    fn continue_from(
        &mut self,
        old: &Manifest,
        teacher: &Teacher,
        env_cfg: &EnvConfig,
    ) -> PolicyResult<()> {
        let refuse = |what: &str, was: String, now: String| {
            Err(PolicyError::Config(format!(
                "--append: the dataset in {} has another {what} ({was}; this recording: {now}); a dataset holds one teacher's labels on one config",
                self.out.display()
            )))
        };
        if old.oracle_hash != teacher.hash {
            return refuse(
                "teacher",
                format!("{} {}", old.oracle, old.oracle_hash),
                format!("{} {}", teacher.name, teacher.hash),
            );
        }
        if &old.env != env_cfg {
            let json = |e: &EnvConfig| serde_json::to_string(e).unwrap_or_default();
            return refuse("config", json(&old.env), json(env_cfg));
        }
        if old.n_robots != self.n {
            return refuse("team size", old.n_robots.to_string(), self.n.to_string());
        }
        let bad = |reason: &str| {
            Err(PolicyError::BadFile {
                path: self.out.join("manifest.json"),
                reason: format!("{reason}; not appending to it"),
            })
        };
        let shard_rows: usize = old.shards.iter().map(|s| s.rows).sum();
        let shard_eps: usize = old.shards.iter().map(|s| s.episodes).sum();
        if shard_rows != old.rows || shard_eps != old.episodes_kept {
            return bad("its totals differ from its shards'");
        }
        let Ok(seq) = u32::try_from(shard_eps * self.n) else {
            return bad("too many sequences for u32 ids");
        };
        self.shards = old.shards.clone();
        self.seq = seq;
        self.run = old.episodes_run;
        self.kept = old.episodes_kept;
        self.kept_cut = old.kept_cut;
        self.failed = old.discarded_failed;
        self.collided = old.discarded_collision;
        // The sums back from the statistics (exact but for the std floor).
        let rows = old.rows as f64;
        for d in 0..2 {
            let (mu, sd) = (
                old.action_stats.mean[d] as f64,
                old.action_stats.std[d] as f64,
            );
            self.sum[d] = mu * rows;
            self.sq[d] = (sd * sd + mu * mu) * rows;
        }
        self.count = rows;
        self.parts = if old.parts.is_empty() {
            vec![Part {
                driver: TEACHER_DRIVES.into(),
                keep: old.keep,
                seed: old.seed,
                episodes_run: old.episodes_run,
                episodes_kept: old.episodes_kept,
                rows: old.rows,
            }]
        } else {
            old.parts.clone()
        };
        Ok(())
    }

    fn add(
        &mut self,
        mut ep: Episode,
        info: EpisodeInfo,
        clean_rows: Option<usize>,
    ) -> PolicyResult<()> {
        self.run += 1;
        self.part.episodes_run += 1;
        let Some(cut) = self
            .part
            .keep
            .rows(info.success, info.collisions, clean_rows)
        else {
            if info.success {
                self.collided += 1;
            } else {
                self.failed += 1;
            }
            return Ok(());
        };
        self.kept += 1;
        self.part.episodes_kept += 1;
        if let Some(k) = cut {
            self.kept_cut += 1;
            ep.obs.iter_mut().for_each(|o| o.truncate(k));
            ep.act.iter_mut().for_each(|a| a.truncate(k));
        }
        self.part.rows += ep.act.iter().map(Vec::len).sum::<usize>();
        for a in ep.act.iter().flatten() {
            for (d, &x) in a.iter().enumerate() {
                self.sum[d] += x as f64;
                self.sq[d] += (x as f64).powi(2);
            }
            self.count += 1.0;
        }
        self.pending.push(ep);
        if self.pending.len() >= self.per_shard {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> PolicyResult<()> {
        let name = format!("shard-{}-{:05}.safetensors", self.tag, self.shards.len());
        self.shards
            .push(write_shard(self.out, &name, &self.pending, self.seq)?);
        self.seq += (self.pending.len() * self.n) as u32;
        self.pending.clear();
        Ok(())
    }

    fn finish(mut self, teacher: &Teacher, env_cfg: &EnvConfig) -> PolicyResult<Manifest> {
        if !self.pending.is_empty() {
            self.flush()?;
        }
        let c = self.count.max(1.0);
        let (sum, sq) = (self.sum, self.sq);
        let mean = [(sum[0] / c) as f32, (sum[1] / c) as f32];
        let std = [
            ((sq[0] / c - (sum[0] / c).powi(2)).max(0.0).sqrt() as f32).max(1e-3),
            ((sq[1] / c - (sum[1] / c).powi(2)).max(0.0).sqrt() as f32).max(1e-3),
        ];
        let rows: usize = self.shards.iter().map(|s| s.rows).sum();
        // The manifest's filter and seed are the first part's.
        let first = self.parts.first().unwrap_or(&self.part);
        let (keep, seed) = (first.keep, first.seed);
        self.parts.push(self.part);
        Ok(Manifest {
            format: FORMAT.into(),
            task: env_cfg.kind().name().into(),
            env: env_cfg.clone(),
            oracle: teacher.name.clone(),
            oracle_hash: teacher.hash.clone(),
            episodes_run: self.run,
            episodes_kept: self.kept,
            discarded_failed: self.failed,
            discarded_collision: self.collided,
            keep,
            kept_cut: self.kept_cut,
            n_robots: self.n,
            rows,
            shards: self.shards,
            action_stats: ActionStats { mean, std },
            seed,
            parts: self.parts,
        })
    }
}

/// A loaded dataset, rows in file order.
pub struct Dataset {
    /// The manifest.
    pub manifest: Manifest,
    /// `[R, 4, 32, 32]` student observations as f32.
    pub obs: Vec<f32>,
    /// `[R, 2]` oracle actions in arena units.
    pub action: Vec<f32>,
    /// `[R]` 1 at the last step of a sequence.
    pub done: Vec<u8>,
    /// `[R]` sequence id (one robot of one episode).
    pub seq: Vec<u32>,
}

impl Dataset {
    /// Reads and checks a `manifest.json`.
    pub fn read_manifest(mp: &Path) -> PolicyResult<Manifest> {
        let text = std::fs::read_to_string(mp).map_err(io_err(mp))?;
        let manifest: Manifest = serde_json::from_str(&text).map_err(|e| PolicyError::BadFile {
            path: mp.to_path_buf(),
            reason: e.to_string(),
        })?;
        if manifest.format != FORMAT {
            return Err(PolicyError::BadFile {
                path: mp.to_path_buf(),
                reason: format!("format `{}`, expected `{FORMAT}`", manifest.format),
            });
        }
        Ok(manifest)
    }

    /// Reads `dir/manifest.json` and its shards; checks the format and counts.
    pub fn load(dir: &Path) -> PolicyResult<Self> {
        let mp = dir.join("manifest.json");
        let manifest = Self::read_manifest(&mp)?;
        let (mut obs, mut action, mut done, mut seq) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for s in &manifest.shards {
            let p: PathBuf = dir.join(&s.file);
            let bad = |reason: String| PolicyError::BadFile {
                path: p.clone(),
                reason,
            };
            let t =
                candle_core::safetensors::load(&p, &Device::Cpu).map_err(|e| bad(e.to_string()))?;
            let get = |k: &str| t.get(k).ok_or_else(|| bad(format!("missing tensor `{k}`")));
            let o = get("obs")?
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            if o.len() != s.rows * 4 * CELLS {
                return Err(bad(format!(
                    "obs has {} values, manifest says {} rows",
                    o.len(),
                    s.rows
                )));
            }
            obs.extend(o);
            action.extend(get("action")?.flatten_all()?.to_vec1::<f32>()?);
            done.extend(get("done")?.to_vec1::<u8>()?);
            seq.extend(get("seq")?.to_vec1::<u32>()?);
        }
        if action.len() != 2 * manifest.rows || done.len() != manifest.rows {
            return Err(PolicyError::BadFile {
                path: mp,
                reason: "row counts differ from the manifest".into(),
            });
        }
        Ok(Self {
            manifest,
            obs,
            action,
            done,
            seq,
        })
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.done.len()
    }
}

/// What the student view of a dataset carries (`codimad dataset-stats`):
/// how often the task's object is in view, and how exactly the ego-velocity
/// channel gives away the previous action.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ViewStats {
    /// Rows (robot-steps).
    pub rows: usize,
    /// Sequences (one robot of one episode).
    pub sequences: usize,
    /// Share of rows whose task channel shows the task's object (value 1:
    /// the evader on pursuit, the box on box pushing, uncovered cells on
    /// coverage).
    pub object_in_view: f64,
    /// Share of rows that show the goal zone (value 0.5; box pushing only).
    pub goal_in_view: f64,
    /// Share of sequences whose first row shows the object.
    pub object_at_start: f64,
    /// Share of sequences that never show the object.
    pub never_object: f64,
    /// Mean `|vel(o_{t+1}) - a_t|` in units of `max_speed`: how well the
    /// next row's ego-velocity channel reproduces the recorded action.
    pub vel_copy_error: f64,
    /// Mean `|a_t|` in units of `max_speed`, the scale of that error.
    pub action_norm: f64,
}

/// Computes [`ViewStats`] of `data`.
pub fn view_stats(data: &Dataset) -> ViewStats {
    let rows = data.rows();
    let vmax = data.manifest.env.common.max_speed;
    let mut s = ViewStats {
        rows,
        ..ViewStats::default()
    };
    let (mut obj, mut goal, mut copy_n) = (0usize, 0usize, 0usize);
    let (mut start_obj, mut seq_seen, mut seq_never) = (0usize, false, 0usize);
    for r in 0..rows {
        let task = &data.obs[r * 4 * CELLS + 3 * CELLS..(r + 1) * 4 * CELLS];
        let has_obj = task.contains(&1.0);
        obj += has_obj as usize;
        goal += task.contains(&0.5) as usize;
        let first = r == 0 || data.seq[r] != data.seq[r - 1];
        if first {
            s.sequences += 1;
            start_obj += has_obj as usize;
            seq_seen = false;
        }
        seq_seen |= has_obj;
        let last = r + 1 == rows || data.seq[r + 1] != data.seq[r];
        if last {
            seq_never += (!seq_seen) as usize;
        } else {
            let next = &data.obs[(r + 1) * 4 * CELLS + CELLS..(r + 1) * 4 * CELLS + 2 * CELLS];
            let v = codimad_sim::read_velocity(next, vmax);
            let a = &data.action[2 * r..2 * r + 2];
            s.vel_copy_error +=
                (((v[0] - a[0]).powi(2) + (v[1] - a[1]).powi(2)).sqrt() / vmax) as f64;
            s.action_norm += ((a[0].powi(2) + a[1].powi(2)).sqrt() / vmax) as f64;
            copy_n += 1;
        }
    }
    let share = |k: usize, n: usize| k as f64 / n.max(1) as f64;
    s.object_in_view = share(obj, rows);
    s.goal_in_view = share(goal, rows);
    s.object_at_start = share(start_obj, s.sequences);
    s.never_object = share(seq_never, s.sequences);
    s.vel_copy_error /= copy_n.max(1) as f64;
    s.action_norm /= copy_n.max(1) as f64;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_filters_keep_what_they_say() {
        for keep in [Keep::Clean, Keep::CutAtCollision] {
            assert_eq!(keep.rows(false, 0, None), None, "failed episodes never");
            assert_eq!(keep.rows(true, 0, None), Some(None), "clean ones whole");
        }
        assert_eq!(Keep::Clean.rows(true, 2, Some(40)), None);
        assert_eq!(Keep::CutAtCollision.rows(true, 2, Some(40)), Some(Some(40)));
        assert_eq!(
            Keep::CutAtCollision.rows(true, 1, Some(MIN_CUT_ROWS - 1)),
            None,
            "too short"
        );
        assert_eq!(Keep::CutAtCollision.rows(false, 1, Some(40)), None);
        assert_eq!(
            "cut-at-collision".parse::<Keep>().ok(),
            Some(Keep::CutAtCollision)
        );
        assert!("cut".parse::<Keep>().is_err());
    }
}
