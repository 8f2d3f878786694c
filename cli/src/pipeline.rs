//! `codimad pipeline`: the whole paper flow for one task or all three —
//! Stage 1 (MAPPO oracle and MAPPO-Local), Stage 2 (the dataset), Stage 3
//! (CoDiMAD, BC-RNN, CoDiMAD w/o RNN over seeds), evaluation, figures, and
//! `results.md` / `results.json` in Table II layout.
//!
//! Every stage writes its artifact folder and, last, a `stage.json` with the
//! hash of everything it depends on (its config and its inputs' hashes). A
//! stage whose `stage.json` matches is skipped, so a run can be stopped and
//! continued; an interrupted MAPPO stage resumes from its checkpoint.
//!
//! The workers step their environments through the embedded server (a
//! loopback HTTP server in this process) unless `--server` names another
//! one or `in-process`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use codimad_policies::eval::{
    evaluate_on, Controller, MappoController, MeanStd, StudentController,
};
use codimad_policies::mappo::{self, ActorKind, MappoConfig, ObsLayout};
use codimad_policies::student::dataset::{
    record_on, record_views, student_env, Dataset, Keep, Recording,
};
use codimad_policies::student::{
    train_student, NoiseMode, NoiseSpec, StudentConfig, StudentKind, StudentPolicy,
};
use codimad_sim::{EnvConfig, RolloutSummary, TaskKind};

use crate::backend::{Backend, ServerSpec};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

/// Arguments of `codimad pipeline`.
#[derive(Args)]
pub struct PipelineArgs {
    /// coverage, pursuit, box or all.
    #[arg(long, default_value = "pursuit")]
    task: String,
    /// demo (one task end to end in minutes, small budgets), cpu (the
    /// reproduction on a laptop-class CPU) or paper (the paper's budgets).
    #[arg(long, value_enum, default_value_t = Preset::Demo)]
    preset: Preset,
    /// Output folder (one sub-folder per task, results.md, results.json).
    #[arg(long, default_value = "runs/pipeline-demo")]
    out: PathBuf,
    /// Where the environments run: `embedded` (a loopback server in this
    /// process), `in-process`, a server URL such as http://127.0.0.1:8765,
    /// or a zenoh endpoint `zenoh:tcp/127.0.0.1:7447[?server=ID]`.
    #[arg(long, default_value = "embedded")]
    server: crate::backend::ServerSpec,
    /// Bearer token of the server named by --server.
    #[arg(long)]
    server_token: Option<String>,
    /// Use this oracle checkpoint (a train-mappo `checkpoint/` folder)
    /// instead of training Stage 1's oracle (one task only).
    #[arg(long)]
    oracle: Option<PathBuf>,
    /// Budget overrides as JSON, e.g. '{"oracle_steps": 200000}' (see
    /// docs/results.md for the fields).
    #[arg(long)]
    budget: Option<String>,
}

/// A pipeline preset: its budgets ([`Budget::preset`]) and its MAPPO
/// network sizes and rollout shape (`MappoConfig::preset`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// One task end to end in minutes, small budgets.
    Demo,
    /// The reproduction on a laptop-class CPU.
    Cpu,
    /// The paper's budgets.
    Paper,
}

impl Preset {
    /// The preset's name (`demo`, `cpu`, `paper`).
    pub fn name(self) -> &'static str {
        match self {
            Preset::Demo => "demo",
            Preset::Cpu => "cpu",
            Preset::Paper => "paper",
        }
    }
}

/// The budgets of a preset.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// MAPPO preset (network sizes, rollout shape).
    pub mappo_preset: Preset,
    /// Oracle training env steps.
    pub oracle_steps: u64,
    /// MAPPO-Local training env steps.
    pub local_steps: u64,
    /// Oracle episodes recorded (more, up to `record_max_episodes`, while
    /// fewer than `min_kept` are kept).
    pub record_episodes: usize,
    /// Upper bound on recorded episodes.
    pub record_max_episodes: usize,
    /// Kept episodes the students need at least.
    pub min_kept: usize,
    /// Student epochs.
    pub student_epochs: usize,
    /// The student's sensing radius (`common.sensing_radius`, the half-width
    /// of its window) the dataset is recorded at; `None`: the task's default.
    #[serde(default)]
    pub sensing_radius: Option<f32>,
    /// Student hyperparameters over `StudentConfig::default()` (a JSON
    /// object of its fields, docs/student.md); `epochs` is `student_epochs`.
    #[serde(default = "empty_object")]
    pub student: serde_json::Value,
    /// Which oracle episodes the dataset keeps (`clean`, the paper's, or
    /// `cut-at-collision`).
    #[serde(default)]
    pub keep: Keep,
    /// Student training seeds (each evaluated with its own episodes).
    pub student_seeds: usize,
    /// Evaluation seeds of the MAPPO policies.
    pub eval_seeds: usize,
    /// Episodes per evaluation seed.
    pub eval_episodes: usize,
    /// What the diffusion students' initial DDIM noise is multiplied by at
    /// evaluation: 1, the presets' value, is the paper's sampler; 0.5 was
    /// chosen on validation seeds (docs/student.md, "Sampling
    /// temperature"); 0 is deterministic. BC-RNN has no noise.
    #[serde(default = "paper_noise_scale")]
    pub noise_scale: f32,
}

/// The paper's sampler: standard-normal initial noise.
fn paper_noise_scale() -> f32 {
    1.0
}

impl Budget {
    /// The budgets of `preset`.
    pub fn preset(preset: Preset) -> Self {
        match preset {
            Preset::Demo => Self {
                mappo_preset: Preset::Demo,
                oracle_steps: 150_000,
                local_steps: 30_000,
                record_episodes: 600,
                record_max_episodes: 1200,
                min_kept: 8,
                student_epochs: 10,
                sensing_radius: None,
                student: serde_json::json!({"lr": STUDENT_LR}),
                keep: Keep::Clean,
                student_seeds: 1,
                eval_seeds: 1,
                eval_episodes: 50,
                noise_scale: paper_noise_scale(),
            },
            Preset::Cpu => Self {
                mappo_preset: Preset::Cpu,
                oracle_steps: 800_000,
                local_steps: 400_000,
                record_episodes: 600,
                record_max_episodes: 2400,
                min_kept: 100,
                student_epochs: 15,
                sensing_radius: None,
                student: serde_json::json!({"lr": STUDENT_LR}),
                keep: Keep::Clean,
                student_seeds: 3,
                eval_seeds: 3,
                eval_episodes: 200,
                noise_scale: paper_noise_scale(),
            },
            Preset::Paper => Self {
                mappo_preset: Preset::Paper,
                oracle_steps: 5_000_000,
                local_steps: 5_000_000,
                record_episodes: 1000,
                record_max_episodes: 4000,
                min_kept: 300,
                student_epochs: 50,
                sensing_radius: None,
                student: serde_json::json!({"lr": STUDENT_LR}),
                keep: Keep::Clean,
                student_seeds: 3,
                eval_seeds: 3,
                eval_episodes: 200,
                noise_scale: paper_noise_scale(),
            },
        }
    }
}

/// The students' learning rate in the presets, chosen from held-out loss
/// (docs/student.md, "Learning rate"); the paper's 1e-4 underfits.
const STUDENT_LR: f64 = 1e-3;

fn empty_object() -> serde_json::Value {
    serde_json::json!({})
}

/// One Table II cell: (metric mean, std, collisions mean, std).
pub type Cell = (f64, f64, f64, f64);

/// A row of Table II: the oracle, the baseline and the three students.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The privileged MAPPO oracle.
    Oracle,
    /// MAPPO on the local view, without distillation.
    MappoLocal,
    /// The regression student.
    BcRnn,
    /// The diffusion student without its GRU.
    CodimadNoRnn,
    /// The paper's student.
    Codimad,
}

impl Method {
    /// Table II's rows, in its order.
    pub const ALL: [Method; 5] = [
        Method::Oracle,
        Method::MappoLocal,
        Method::BcRnn,
        Method::CodimadNoRnn,
        Method::Codimad,
    ];

    /// The key of `results.json` (`mappo-local`, ...).
    pub fn key(self) -> &'static str {
        match self {
            Method::Oracle => "oracle",
            Method::MappoLocal => "mappo-local",
            Method::BcRnn => "bc-rnn",
            Method::CodimadNoRnn => "codimad-no-rnn",
            Method::Codimad => "codimad",
        }
    }

    /// The name in the table.
    pub fn display(self) -> &'static str {
        match self {
            Method::Oracle => "MAPPO-Oracle (privileged)",
            Method::MappoLocal => "MAPPO-Local",
            Method::BcRnn => "BC-RNN",
            Method::CodimadNoRnn => "CoDiMAD w/o RNN",
            Method::Codimad => "CoDiMAD",
        }
    }

    /// The paper's Table II cells (coverage, pursuit, box).
    pub fn paper(self) -> [Cell; 3] {
        match self {
            Method::Oracle => [
                (97.6, 0.3, 0.42, 0.22),
                (99.1, 0.6, 0.83, 0.15),
                (98.2, 1.4, 1.18, 0.05),
            ],
            Method::MappoLocal => [
                (83.7, 1.0, 0.71, 0.22),
                (14.2, 1.0, 1.89, 0.40),
                (18.0, 4.3, 1.17, 0.13),
            ],
            Method::BcRnn => [
                (80.9, 0.9, 10.37, 1.15),
                (90.3, 1.7, 3.41, 0.48),
                (6.5, 2.5, 10.32, 0.67),
            ],
            Method::CodimadNoRnn => [
                (94.8, 0.3, 0.81, 0.10),
                (84.0, 3.5, 1.41, 0.27),
                (68.9, 0.5, 2.39, 0.27),
            ],
            Method::Codimad => [
                (95.7, 0.7, 0.55, 0.08),
                (90.6, 1.8, 0.80, 0.06),
                (72.2, 0.5, 2.37, 0.20),
            ],
        }
    }
}

impl From<StudentKind> for Method {
    /// The row of a student.
    fn from(kind: StudentKind) -> Self {
        match kind {
            StudentKind::Codimad => Method::Codimad,
            StudentKind::BcRnn => Method::BcRnn,
            StudentKind::CodimadNoRnn => Method::CodimadNoRnn,
        }
    }
}

/// One method's evaluation on one task: means and standard deviations over
/// its seeds (students: one per student seed), and each seed's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MethodEval {
    /// Mean over seeds of the per-seed metric mean.
    pub metric_mean: f64,
    /// Standard deviation over seeds of the per-seed metric mean.
    pub metric_std: f64,
    /// Mean over seeds of the per-seed collisions per episode.
    pub collisions_mean: f64,
    /// Standard deviation of those.
    pub collisions_std: f64,
    /// Seeds evaluated.
    pub seeds: usize,
    /// Episodes per seed.
    pub episodes: usize,
    /// Each seed's summary.
    pub per_seed: Vec<RolloutSummary>,
}

impl MethodEval {
    /// The aggregate of per-seed summaries.
    pub fn of(per_seed: Vec<RolloutSummary>) -> Self {
        let m = MeanStd::of(&per_seed.iter().map(|r| r.metric_mean).collect::<Vec<_>>());
        let c = MeanStd::of(
            &per_seed
                .iter()
                .map(|r| r.collisions_mean)
                .collect::<Vec<_>>(),
        );
        Self {
            metric_mean: m.mean,
            metric_std: m.std,
            collisions_mean: c.mean,
            collisions_std: c.std,
            seeds: per_seed.len(),
            episodes: per_seed.first().map(|r| r.episodes).unwrap_or(0),
            per_seed,
        }
    }
}

/// One task's Table II column: every method evaluated.
pub type TaskEval = BTreeMap<Method, MethodEval>;

/// The pipeline's results by task name (`results.json`'s `results`).
pub type Results = BTreeMap<String, TaskEval>;

const STUDENTS: [StudentKind; 3] = [
    StudentKind::Codimad,
    StudentKind::BcRnn,
    StudentKind::CodimadNoRnn,
];

/// FNV-1a of a JSON value's text: stable across runs and platforms.
fn hash(v: &serde_json::Value) -> String {
    fnv1a(v.to_string().as_bytes())
}

/// A stage's record, written last.
#[derive(Serialize, Deserialize)]
struct StageRecord {
    stage: String,
    hash: String,
    inputs: serde_json::Value,
    wall_s: f64,
    #[serde(default)]
    result: serde_json::Value,
}

/// What every stage reads.
#[derive(Clone, Copy)]
struct Ctx<'a> {
    budget: &'a Budget,
    backend: &'a Backend,
    /// The diffusion students' sampling noise at evaluation (`budget.noise_scale`).
    noise: NoiseSpec,
}

fn read_record(dir: &Path) -> Option<StageRecord> {
    let text = std::fs::read_to_string(dir.join("stage.json")).ok()?;
    serde_json::from_str(&text).ok()
}

fn write_record(dir: &Path, rec: &StageRecord) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let bytes = serde_json::to_vec_pretty(rec)?;
    codimad_sim::files::replace_file(&dir.join("stage.json"), |tmp| std::fs::write(tmp, &bytes))?;
    Ok(())
}

/// Runs `work` unless `dir` holds a record of the same inputs; returns the
/// stage's hash and result.
fn stage(
    log: &mut Vec<String>,
    label: &str,
    dir: &Path,
    inputs: serde_json::Value,
    work: impl FnOnce(&Path, bool) -> Result<serde_json::Value>,
) -> Result<(String, serde_json::Value)> {
    let h = hash(&inputs);
    if let Some(rec) = read_record(dir) {
        if rec.hash == h {
            let line = format!("{label}: up to date ({}), skipped", dir.display());
            println!("{line}");
            log.push(format!("{line}; it took {:.0} s when it ran", rec.wall_s));
            return Ok((h, rec.result));
        }
        println!("{label}: inputs changed, redoing {}", dir.display());
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    // Same inputs but no record: an interrupted run, resumable where the
    // stage supports it.
    let pending = dir.join("pending.json");
    let resume = std::fs::read_to_string(&pending)
        .ok()
        .is_some_and(|p| p.trim() == h);
    if !resume && dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir)?;
    std::fs::write(&pending, &h)?;
    println!(
        "{label}: running{} -> {}",
        if resume { " (resuming)" } else { "" },
        dir.display()
    );
    let t0 = Instant::now();
    let result = work(dir, resume).with_context(|| format!("{label} failed"))?;
    let wall_s = t0.elapsed().as_secs_f64();
    write_record(
        dir,
        &StageRecord {
            stage: label.into(),
            hash: h.clone(),
            inputs,
            wall_s,
            result: result.clone(),
        },
    )?;
    std::fs::remove_file(&pending).ok();
    let line = format!("{label}: done in {wall_s:.0} s");
    println!("{line}");
    log.push(line);
    Ok((h, result))
}

fn bar(len: u64, unit: &str) -> Result<ProgressBar> {
    let b = ProgressBar::new(len);
    b.set_style(ProgressStyle::with_template(&format!(
        "  {{msg:36}} [{{bar:30}}] {{pos}}/{{len}} {unit}, eta {{eta}}"
    ))?);
    Ok(b)
}

fn train_mappo_stage(
    ctx: Ctx<'_>,
    env_cfg: &EnvConfig,
    kind: ActorKind,
    steps: u64,
    dir: &Path,
    resume: bool,
) -> Result<serde_json::Value> {
    let mut cfg = MappoConfig::preset_for(ctx.budget.mappo_preset.name(), env_cfg.kind())
        .map_err(anyhow::Error::msg)?;
    cfg.total_env_steps = steps;
    let layout = ObsLayout::new(kind);
    let mut env = ctx.backend.env(env_cfg, cfg.num_envs, 0, layout.views())?;
    let mut eval_env = ctx
        .backend
        .env(env_cfg, cfg.eval_episodes.min(100), 0, layout.views())?;
    let iters = steps.div_ceil((cfg.num_envs * cfg.rollout_len) as u64);
    let b = bar(iters, "iters")?;
    let metric = env_cfg.kind().metric_name();
    let spec = mappo::RunSpec {
        env_cfg,
        kind,
        cfg: &cfg,
        seed: 0,
        out_dir: dir,
        resume,
    };
    mappo::train(
        env.as_mut(),
        eval_env.as_mut(),
        &spec,
        &mut |s: &mappo::IterStats| {
            b.set_position(s.iteration as u64);
            b.set_message(format!(
                "{:.0} steps/s, {metric} {:.1}",
                s.steps_per_s, s.metric_mean
            ));
        },
    )?;
    b.finish_and_clear();
    Ok(serde_json::json!({ "env_steps": steps }))
}

/// Evaluates `ctrl` over `episodes` episodes with eval seed `s`.
fn eval_one(
    ctx: Ctx<'_>,
    ctrl: &mut dyn Controller,
    env_cfg: &EnvConfig,
    s: usize,
    b: &ProgressBar,
) -> Result<RolloutSummary> {
    let episodes = ctx.budget.eval_episodes;
    let mut env = ctx
        .backend
        .env(env_cfg, episodes.min(50), 0, ctrl.views())?;
    let infos = evaluate_on(
        ctrl,
        env.as_mut(),
        episodes,
        3_000_000 + 100_000 * s as u64,
        &mut |k| b.inc(k as u64),
    )?;
    Ok(RolloutSummary::from_infos(&infos))
}

/// The sentence of results.md that says how the diffusion students sampled.
fn sampler_note(noise_scale: f32) -> String {
    if noise_scale == paper_noise_scale() {
        " The diffusion students sample with the paper's sampler (noise scale 1).\n\n".into()
    } else {
        format!(" The diffusion students sample with their initial noise scaled by {noise_scale} (budget `noise_scale`; the paper's sampler is 1).\n\n")
    }
}

/// One task through every stage; returns its evaluation.
fn run_task(
    ctx: Ctx<'_>,
    log: &mut Vec<String>,
    task: TaskKind,
    out: &Path,
    oracle: Option<&Path>,
) -> Result<TaskEval> {
    let t = TaskRun::new(ctx, task, out)?;
    let oracle = match oracle {
        Some(p) => t.given_oracle(log, p)?,
        None => t.oracle_stage(log)?,
    };
    let local = t.local_stage(log)?;
    let data = t.dataset_stage(log, &oracle)?;
    let dataset = Dataset::load(&data.dir)?;
    let students = t.student_stages(log, &data, &dataset)?;
    let eval = t.eval_stage(log, &oracle, &local, &students)?;
    t.figures(log, oracle.trained_here, &local, &dataset)?;
    Ok(eval)
}

/// What a stage leaves for the next ones: the hash of its inputs (which
/// the stages after it take as theirs) and its folder.
struct Done {
    hash: String,
    dir: PathBuf,
}

/// The oracle a task's students distil.
struct Oracle {
    /// The hash of its actor (given) or of its stage's inputs (trained).
    hash: String,
    /// Its `checkpoint/` folder.
    dir: PathBuf,
    /// Trained by this pipeline (its training curve goes in the figures).
    trained_here: bool,
}

/// The stages of one task.
struct TaskRun<'a> {
    ctx: Ctx<'a>,
    budget: &'a Budget,
    task: TaskKind,
    env_cfg: EnvConfig,
    cfg_json: serde_json::Value,
    tdir: PathBuf,
}

/// Stages of a task, for the `[task k/N]` labels.
const N_STAGES: usize = 6;

impl<'a> TaskRun<'a> {
    fn new(ctx: Ctx<'a>, task: TaskKind, out: &Path) -> Result<Self> {
        let env_cfg = EnvConfig::new(task);
        Ok(Self {
            ctx,
            budget: ctx.budget,
            task,
            cfg_json: serde_json::to_value(&env_cfg)?,
            env_cfg,
            tdir: out.join(task.name()),
        })
    }

    fn label(&self, k: usize, what: &str) -> String {
        format!("[{} {k}/{N_STAGES}] {what}", self.task.name())
    }

    /// Stage 1 skipped: the oracle checkpoint given with `--oracle`.
    fn given_oracle(&self, log: &mut Vec<String>, p: &Path) -> Result<Oracle> {
        let actor = std::fs::read(p.join("actor.safetensors"))
            .with_context(|| format!("--oracle {}: no actor.safetensors", p.display()))?;
        let (_, meta) = codimad_policies::mappo::MappoModel::load(p)?;
        anyhow::ensure!(
            meta.env.kind() == self.task,
            "--oracle {} is a {} oracle",
            p.display(),
            meta.env.kind()
        );
        println!("{}: using {}", self.label(1, "oracle"), p.display());
        log.push(format!(
            "{}: given ({})",
            self.label(1, "oracle"),
            p.display()
        ));
        Ok(Oracle {
            hash: fnv1a(&actor),
            dir: p.to_path_buf(),
            trained_here: false,
        })
    }

    /// Stage 1: the privileged oracle.
    fn oracle_stage(&self, log: &mut Vec<String>) -> Result<Oracle> {
        let b = self.budget;
        let dir = self.tdir.join("oracle");
        let mut inputs = serde_json::json!({"stage": "oracle", "env": self.cfg_json, "mappo": b.mappo_preset, "steps": b.oracle_steps});
        // The box oracle reads the state (`MappoConfig::preset_for`): a
        // map-only box oracle of an older version is not reused.
        if MappoConfig::preset_for(b.mappo_preset.name(), self.task).is_ok_and(|c| c.state_input) {
            inputs["state_input"] = true.into();
        }
        let label = self.label(1, "oracle (MAPPO, privileged)");
        let (hash, _) = stage(log, &label, &dir, inputs, |d, resume| {
            let steps = b.oracle_steps;
            train_mappo_stage(self.ctx, &self.env_cfg, ActorKind::Oracle, steps, d, resume)
        })?;
        Ok(Oracle {
            hash,
            dir: dir.join("checkpoint"),
            trained_here: true,
        })
    }

    /// Stage 2: MAPPO-Local, the baseline without distillation.
    fn local_stage(&self, log: &mut Vec<String>) -> Result<Done> {
        let b = self.budget;
        let dir = self.tdir.join("mappo-local");
        let inputs = serde_json::json!({"stage": "mappo-local", "env": self.cfg_json, "mappo": b.mappo_preset, "steps": b.local_steps});
        let (hash, _) = stage(
            log,
            &self.label(2, "MAPPO-Local"),
            &dir,
            inputs,
            |d, resume| {
                let steps = b.local_steps;
                train_mappo_stage(self.ctx, &self.env_cfg, ActorKind::Local, steps, d, resume)
            },
        )?;
        Ok(Done { hash, dir })
    }

    /// Stage 3: the oracle's dataset, recorded on the student's config;
    /// more episodes (doubling, up to the budget's most) while too few are
    /// kept.
    fn dataset_stage(&self, log: &mut Vec<String>, oracle: &Oracle) -> Result<Done> {
        let b = self.budget;
        let dir = self.tdir.join("dataset");
        let (_, oracle_meta) = codimad_policies::mappo::MappoModel::load(&oracle.dir)?;
        let rec_cfg = student_env(&oracle_meta.env, b.sensing_radius)?;
        let mut inputs = serde_json::json!({"stage": "dataset", "oracle": oracle.hash, "episodes": b.record_episodes, "max": b.record_max_episodes, "min_kept": b.min_kept});
        if rec_cfg != oracle_meta.env {
            inputs["env"] = serde_json::to_value(&rec_cfg)?;
        }
        if b.keep != Keep::Clean {
            inputs["keep"] = serde_json::to_value(b.keep)?;
        }
        let label = self.label(3, "dataset (oracle rollouts)");
        let (hash, _) = stage(log, &label, &dir, inputs, |d, _| {
            let mut episodes = b.record_episodes;
            loop {
                let m = self.record(&oracle.dir, &rec_cfg, episodes, d)?;
                if m.episodes_kept >= b.min_kept {
                    return Ok(serde_json::to_value(&m)?);
                }
                if episodes >= b.record_max_episodes {
                    bail!(
                        "the oracle kept only {} of {} episodes (successful and collision-free), fewer than the {} the students need: train the oracle longer (budget oracle_steps) or pass --oracle",
                        m.episodes_kept, m.episodes_run, b.min_kept
                    );
                }
                episodes = (episodes * 2).min(b.record_max_episodes);
                println!("  too few kept: recording {episodes} episodes");
            }
        })?;
        Ok(Done { hash, dir })
    }

    /// One recording of `episodes` oracle episodes into `out`.
    fn record(
        &self,
        oracle_dir: &Path,
        rec_cfg: &EnvConfig,
        episodes: usize,
        out: &Path,
    ) -> Result<codimad_policies::student::dataset::Manifest> {
        let (model, _) = codimad_policies::mappo::MappoModel::load(oracle_dir)?;
        let b = bar(episodes as u64, "episodes")?;
        let views = record_views(&model);
        let mut env = self
            .ctx
            .backend
            .env(rec_cfg, episodes.min(32), 2_000_000, views)?;
        let m = record_on(
            env.as_mut(),
            rec_cfg,
            oracle_dir,
            &Recording::new(self.budget.keep, episodes, 2_000_000),
            None,
            out,
            &mut |done, kept| {
                b.set_position(done as u64);
                b.set_message(format!("kept {kept}"));
            },
        )?;
        b.finish_and_clear();
        println!(
            "  {} episodes, kept {} ({} failed, {} with collisions), {} rows",
            m.episodes_run, m.episodes_kept, m.discarded_failed, m.discarded_collision, m.rows
        );
        Ok(m)
    }

    /// Stage 4: every student kind × seed; returns their stage hashes.
    fn student_stages(
        &self,
        log: &mut Vec<String>,
        data: &Done,
        dataset: &Dataset,
    ) -> Result<Vec<String>> {
        let b = self.budget;
        let mut hashes = Vec::new();
        for kind in STUDENTS {
            for seed in 0..b.student_seeds as u64 {
                let name = format!("{}-s{seed}", kind.name());
                let dir = self.tdir.join(&name);
                let mut cfg = crate::patch_config(
                    StudentConfig::default(),
                    &b.student.to_string(),
                    "budget.student",
                )?;
                cfg.epochs = b.student_epochs;
                let mut inputs = serde_json::json!({"stage": "student", "data": data.hash, "kind": kind.name(), "seed": seed, "epochs": b.student_epochs});
                if b.student.as_object().is_some_and(|o| !o.is_empty()) {
                    inputs["student"] = serde_json::to_value(&cfg)?;
                }
                let label = self.label(4, &format!("student {name}"));
                let (h, _) = stage(log, &label, &dir, inputs, |d, resume| {
                    let bar = bar(cfg.epochs as u64, "epochs")?;
                    train_student(dataset, &data.dir, kind, &cfg, seed, d, resume, &mut |s| {
                        bar.set_position(s.epoch as u64);
                        bar.set_message(format!("loss {:.4}", s.loss));
                    })?;
                    bar.finish_and_clear();
                    Ok(serde_json::json!({}))
                })?;
                hashes.push(h);
            }
        }
        Ok(hashes)
    }

    /// Stage 5: every policy over the budget's seeds × episodes.
    fn eval_stage(
        &self,
        log: &mut Vec<String>,
        oracle: &Oracle,
        local: &Done,
        students: &[String],
    ) -> Result<TaskEval> {
        let b = self.budget;
        let dir = self.tdir.join("eval");
        let mut inputs = serde_json::json!({"stage": "eval", "oracle": oracle.hash, "local": local.hash, "students": students, "seeds": b.eval_seeds, "episodes": b.eval_episodes});
        // (only when it is not the paper's sampler, so that the records of
        // runs from before the field existed stay up to date)
        if b.noise_scale != paper_noise_scale() {
            inputs["noise_scale"] = b.noise_scale.into();
        }
        let label = self.label(5, "evaluation");
        let work = |_: &Path, _: bool| Ok(serde_json::to_value(self.evaluate(oracle, local)?)?);
        let (_, eval) = stage(log, &label, &dir, inputs.clone(), work)?;
        match serde_json::from_value(eval) {
            Ok(e) => Ok(e),
            Err(e) => {
                // A record of an older layout: redone once.
                println!("{label}: its stage.json does not read back ({e}), redoing");
                std::fs::remove_file(dir.join("stage.json"))?;
                let (_, eval) = stage(log, &label, &dir, inputs, work)?;
                serde_json::from_value(eval).context("the evaluation's stage.json")
            }
        }
    }

    /// Every method over the budget's seeds × episodes.
    fn evaluate(&self, oracle: &Oracle, local: &Done) -> Result<TaskEval> {
        let b = self.budget;
        let mut out = TaskEval::new();
        let total = (2 * b.eval_seeds + 3 * b.student_seeds) * b.eval_episodes;
        let bar = bar(total as u64, "episodes")?;
        for (method, dir) in [
            (Method::Oracle, oracle.dir.clone()),
            (Method::MappoLocal, local.dir.join("checkpoint")),
        ] {
            bar.set_message(method.key().to_string());
            let (mut c, cfg) = MappoController::load(&dir)?;
            let per: Vec<RolloutSummary> = (0..b.eval_seeds)
                .map(|s| eval_one(self.ctx, &mut c, &cfg, s, &bar))
                .collect::<Result<_>>()?;
            out.insert(method, MethodEval::of(per));
        }
        for kind in STUDENTS {
            bar.set_message(kind.name().to_string());
            let per: Vec<RolloutSummary> = (0..b.student_seeds)
                .map(|s| {
                    let dir = self.tdir.join(format!("{}-s{s}", kind.name()));
                    let pol = StudentPolicy::load(&dir, s as u64)?;
                    let pol = match kind {
                        StudentKind::BcRnn => pol,
                        StudentKind::Codimad | StudentKind::CodimadNoRnn => {
                            pol.with_noise(self.ctx.noise)
                        }
                    };
                    let cfg = pol.meta().env.clone();
                    eval_one(self.ctx, &mut StudentController(pol), &cfg, s, &bar)
                })
                .collect::<Result<_>>()?;
            out.insert(Method::from(kind), MethodEval::of(per));
        }
        bar.finish_and_clear();
        Ok(out)
    }

    /// Stage 6: training curves, Fig. 4 (pursuit) and Fig. 5 (not box).
    fn figures(
        &self,
        log: &mut Vec<String>,
        oracle_trained: bool,
        local: &Done,
        dataset: &Dataset,
    ) -> Result<()> {
        let fig_dir = self.tdir.join("figures");
        std::fs::create_dir_all(&fig_dir)?;
        let t0 = Instant::now();
        let mut runs = Vec::new();
        if oracle_trained {
            runs.push(self.tdir.join("oracle"));
        }
        runs.push(local.dir.clone());
        crate::plot::training_figure(&runs, &fig_dir.join("training.png"))?;
        let mut figs = vec!["training.png".to_string()];
        let s0 = |k: StudentKind| self.tdir.join(format!("{}-s0", k.name()));
        if self.task == TaskKind::Pursuit {
            let note = crate::figures::fig4(
                dataset,
                &s0(StudentKind::Codimad),
                &s0(StudentKind::BcRnn),
                &fig_dir.join("fig4_modes.png"),
            )?;
            println!("  fig 4: {note}");
            figs.push("fig4_modes.png".into());
        }
        if self.task != TaskKind::BoxPushing {
            crate::figures::fig5(
                &s0(StudentKind::Codimad),
                &s0(StudentKind::BcRnn),
                &fig_dir.join("fig5_rollouts.png"),
            )?;
            figs.push("fig5_rollouts.png".into());
        }
        let secs = t0.elapsed().as_secs_f64();
        let line = format!(
            "{}: {} in {secs:.0} s",
            self.label(6, "figures"),
            figs.join(", ")
        );
        println!("{line}");
        log.push(line);
        Ok(())
    }
}

/// FNV-1a of bytes, as 16 hex digits (the stages' input hashes).
fn fnv1a(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

fn fmt_cell(v: &MethodEval) -> (String, String) {
    (
        format!("{:.1} ± {:.1}", v.metric_mean, v.metric_std),
        format!("{:.2} ± {:.2}", v.collisions_mean, v.collisions_std),
    )
}

/// `results.md` in Table II layout, ours beside the paper's.
fn results_md(
    preset: Preset,
    results: &Results,
    log: &[String],
    backend: &str,
    noise_scale: f32,
) -> String {
    let tasks = [TaskKind::Coverage, TaskKind::Pursuit, TaskKind::BoxPushing];
    let mut s = String::new();
    s.push_str(&format!(
        "# Table II, reproduced (preset `{}`)\n\nWritten by `codimad pipeline --preset {}`; environments on the {backend}.\n",
        preset.name(),
        preset.name()
    ));
    if preset == Preset::Demo {
        s.push_str("\n**Demo budgets**: a few minutes of training per stage. These numbers show that the flow runs end to end; they are not a reproduction of the paper (use `--preset cpu`).\n");
    }
    s.push_str("\nEach cell: ours (mean ± std across seeds) / paper. Metric: coverage rate, capture rate, success rate (%); collisions per episode (inter-robot + obstacle).");
    s.push_str(&sampler_note(noise_scale));
    s.push_str("| Method | Coverage % | Collisions | Pursuit capture % | Collisions | Box success % | Collisions |\n|---|---|---|---|---|---|---|\n");
    for method in Method::ALL {
        s.push_str(&format!("| {} |", method.display()));
        for (t, task) in tasks.iter().enumerate() {
            let p = method.paper()[t];
            match results.get(task.name()).and_then(|r| r.get(&method)) {
                Some(v) => {
                    let (m, c) = fmt_cell(v);
                    s.push_str(&format!(" {m} / {:.1} | {c} / {:.2} |", p.0, p.2));
                }
                None => s.push_str(&format!(" – / {:.1} | – / {:.2} |", p.0, p.2)),
            }
        }
        s.push('\n');
    }
    s.push_str("\n## The paper's claims on our environments\n\n");
    for task in tasks {
        let Some(r) = results.get(task.name()) else {
            continue;
        };
        let metric = |m: Method| r.get(&m).map(|v| v.metric_mean);
        let collisions = |m: Method| r.get(&m).map(|v| v.collisions_mean);
        let claim = |ok: Option<bool>, text: String| {
            format!(
                "- {}: {text}\n",
                match ok {
                    Some(true) => "holds",
                    Some(false) => "does NOT hold",
                    None => "n/a",
                }
            )
        };
        let (cm, bm) = (metric(Method::Codimad), metric(Method::BcRnn));
        let (cc, bc) = (collisions(Method::Codimad), collisions(Method::BcRnn));
        s.push_str(&format!("**{}**\n", task.name()));
        s.push_str(&claim(
            cm.zip(bm).map(|(a, b)| a >= b),
            format!(
                "CoDiMAD metric ≥ BC-RNN ({:.1} vs {:.1})",
                cm.unwrap_or(f64::NAN),
                bm.unwrap_or(f64::NAN)
            ),
        ));
        s.push_str(&claim(
            cc.zip(bc).map(|(a, b)| a < b),
            format!(
                "CoDiMAD collisions < BC-RNN ({:.2} vs {:.2})",
                cc.unwrap_or(f64::NAN),
                bc.unwrap_or(f64::NAN)
            ),
        ));
        if task != TaskKind::Coverage {
            let lm = metric(Method::MappoLocal);
            s.push_str(&claim(
                cm.zip(lm).map(|(a, b)| a > b),
                format!(
                    "CoDiMAD metric > MAPPO-Local ({:.1} vs {:.1})",
                    cm.unwrap_or(f64::NAN),
                    lm.unwrap_or(f64::NAN)
                ),
            ));
        }
        if task == TaskKind::Pursuit {
            let nm = metric(Method::CodimadNoRnn);
            s.push_str(&claim(
                cm.zip(nm).map(|(a, b)| a >= b),
                format!(
                    "CoDiMAD metric ≥ CoDiMAD w/o RNN ({:.1} vs {:.1})",
                    cm.unwrap_or(f64::NAN),
                    nm.unwrap_or(f64::NAN)
                ),
            ));
        }
        s.push('\n');
    }
    s.push_str("## Stages\n\n");
    for l in log {
        s.push_str(&format!("- {l}\n"));
    }
    s
}

/// `results.json`: the preset, its budget, our results and the paper's.
#[derive(Serialize, Deserialize)]
pub struct ResultsFile {
    /// The preset run.
    pub preset: Preset,
    /// Its budgets, after `--budget`.
    pub budget: Budget,
    /// Our Table II, by task name.
    pub results: Results,
    /// The paper's Table II (coverage, pursuit, box per method).
    pub paper: BTreeMap<Method, [PaperCell; 3]>,
}

/// One of the paper's Table II cells.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct PaperCell {
    /// Metric mean (%).
    pub metric_mean: f64,
    /// Its standard deviation.
    pub metric_std: f64,
    /// Collisions per episode.
    pub collisions_mean: f64,
    /// Their standard deviation.
    pub collisions_std: f64,
}

impl From<Cell> for PaperCell {
    fn from(c: Cell) -> Self {
        Self {
            metric_mean: c.0,
            metric_std: c.1,
            collisions_mean: c.2,
            collisions_std: c.3,
        }
    }
}

/// One run of the pipeline, as a library call: `codimad pipeline` builds
/// one from its flags, tests build one directly.
pub struct Pipeline {
    /// The tasks, in order.
    pub tasks: Vec<TaskKind>,
    /// The preset (named in results.md).
    pub preset: Preset,
    /// The budgets: the preset's, or overridden.
    pub budget: Budget,
    /// Output folder (one sub-folder per task, results.md, results.json).
    pub out: PathBuf,
    /// An oracle checkpoint to distil instead of training one (one task).
    pub oracle: Option<PathBuf>,
    /// Where the environments run.
    pub server: ServerSpec,
    /// Bearer token of `server`.
    pub server_token: Option<String>,
}

impl Pipeline {
    /// `task` with `preset`'s budgets into `out`, on the embedded server.
    pub fn new(task: TaskKind, preset: Preset, out: impl Into<PathBuf>) -> Self {
        Self {
            tasks: vec![task],
            preset,
            budget: Budget::preset(preset),
            out: out.into(),
            oracle: None,
            server: ServerSpec::Embedded,
            server_token: None,
        }
    }

    /// Runs every stage of every task (skipping those already done), writes
    /// results.json and results.md, and returns what results.json holds.
    pub fn run(&self) -> Result<ResultsFile> {
        let (tasks, budget) = (&self.tasks, &self.budget);
        anyhow::ensure!(!tasks.is_empty(), "no task to run");
        anyhow::ensure!(
            self.oracle.is_none() || tasks.len() == 1,
            "--oracle names one oracle: use it with one --task"
        );
        anyhow::ensure!(
            budget.student_seeds >= 1 && budget.eval_seeds >= 1 && budget.eval_episodes >= 1,
            "--budget: student_seeds, eval_seeds and eval_episodes must be at least 1"
        );
        let noise = NoiseSpec::new(NoiseMode::PerStep, budget.noise_scale)
            .map_err(|e| anyhow::anyhow!("--budget: noise_scale: {e}"))?;
        let backend = Backend::new(&self.server, self.server_token.clone())?;
        let names: Vec<&str> = tasks.iter().map(|t| t.name()).collect();
        println!(
            "pipeline: preset {} ({}), tasks {}, environments on the {}, output {}",
            self.preset.name(),
            serde_json::to_string(budget)?,
            names.join(", "),
            backend.describe(),
            self.out.display()
        );
        std::fs::create_dir_all(&self.out)?;
        let ctx = Ctx {
            budget,
            backend: &backend,
            noise,
        };
        let mut log = Vec::new();
        let t0 = Instant::now();
        let results_path = self.out.join("results.json");
        let mut all = earlier_results(&results_path);
        for &task in tasks {
            let r = run_task(ctx, &mut log, task, &self.out, self.oracle.as_deref())?;
            all.insert(task.name().to_string(), r);
        }
        let file = ResultsFile {
            preset: self.preset,
            budget: budget.clone(),
            paper: Method::ALL
                .iter()
                .map(|&m| (m, m.paper().map(PaperCell::from)))
                .collect(),
            results: all,
        };
        std::fs::write(&results_path, serde_json::to_vec_pretty(&file)?)?;
        let md = results_md(
            self.preset,
            &file.results,
            &log,
            &backend.describe(),
            budget.noise_scale,
        );
        std::fs::write(self.out.join("results.md"), &md)?;
        println!("\n{md}");
        println!(
            "pipeline finished in {:.0} s: {} and {}",
            t0.elapsed().as_secs_f64(),
            self.out.join("results.md").display(),
            results_path.display()
        );
        Ok(file)
    }
}

/// The results of an earlier run into the same folder, task by task (the
/// other tasks of a `--task X` run stay in results.json); a task that does
/// not read back is left out, with a warning.
fn earlier_results(path: &Path) -> Results {
    let Some(v) = std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    else {
        return Results::new();
    };
    let mut out = Results::new();
    for (task, r) in v["results"].as_object().into_iter().flatten() {
        match serde_json::from_value::<TaskEval>(r.clone()) {
            Ok(e) => {
                out.insert(task.clone(), e);
            }
            Err(e) => println!(
                "warning: {}: the results of `{task}` do not read back ({e}); left out",
                path.display()
            ),
        }
    }
    out
}

/// `codimad pipeline`: the flags into a [`Pipeline`], run.
pub fn run(a: PipelineArgs) -> Result<()> {
    let tasks: Vec<TaskKind> = match a.task.as_str() {
        "all" => TaskKind::ALL.to_vec(),
        t => vec![t
            .parse()
            .map_err(|e| anyhow::anyhow!("--task: {e} (or all)"))?],
    };
    let mut budget = Budget::preset(a.preset);
    if let Some(s) = a.budget.as_deref() {
        budget = crate::patch_config(budget, s, "--budget")?;
    }
    Pipeline {
        tasks,
        preset: a.preset,
        budget,
        out: a.out,
        oracle: a.oracle,
        server: a.server,
        server_token: a.server_token,
    }
    .run()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The hand-written names are the serde names (results.json keys, the
    /// stage hashes' `mappo` field) and the clap values.
    #[test]
    fn names_agree_with_serde_and_clap() {
        for m in Method::ALL {
            assert_eq!(serde_json::to_value(m).unwrap(), m.key());
        }
        for p in [Preset::Demo, Preset::Cpu, Preset::Paper] {
            assert_eq!(serde_json::to_value(p).unwrap(), p.name());
            let clap_name = p.to_possible_value().map(|v| v.get_name().to_string());
            assert_eq!(clap_name.as_deref(), Some(p.name()));
            assert_eq!(Budget::preset(p).mappo_preset, p);
        }
        for k in STUDENTS {
            assert_eq!(Method::from(k).key(), k.name());
        }
    }
}
