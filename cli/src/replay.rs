//! `--save-episodes DIR [--save-max K]` of `codimad eval` and `codimad
//! record`: whole episodes written as replay files for the viewer (format:
//! `codimad_server::http::viewer::replay`, documented in docs/viewer.md).
//!
//! Saving must not change what is evaluated or recorded. [`RecordingEnv`]
//! is the in-process batch the policies' loops run on, with the same
//! same-step autoreset, seeds and bits as `LocalEnv`; it only adds a look
//! at each env after every step (it steps a batch with autoreset disabled
//! and resets ended envs itself, so the last state of an episode can be
//! saved before the reset). Scripted and random teams get
//! [`rollout_team_saving`], the loop of `codimad_sim::rollout_team` with
//! the same look.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use codimad_policies::envs::TrainEnv;
use codimad_policies::PolicyResult;
use codimad_server::http::viewer::frame::{ObsGrids, Scene, State};
use codimad_server::http::viewer::replay::{
    self, ReplayFrame, ReplayHeader, REPLAY_FORMAT, REPLAY_SUFFIX, REPLAY_VERSION,
};
use codimad_sim::{
    AutoresetMode, BatchConfig, EnvConfig, EpisodeInfo, RandomTeam, ScriptedTeam, Team, TeamKind,
    VecEnv, View, ViewSet,
};

/// The grid views a saved episode carries for the inspector.
pub fn grid_views() -> ViewSet {
    ViewSet::of(&[View::OracleLocal, View::OracleGlobal, View::Student])
}

/// The `--save-episodes` / `--save-max` flags, shared by eval and record.
#[derive(clap::Args, Debug, Clone)]
pub struct SaveArgs {
    /// Save episodes as replay files for the viewer into DIR
    /// (`codimad serve --replays DIR`; format in docs/viewer.md).
    #[arg(long, value_name = "DIR")]
    pub save_episodes: Option<PathBuf>,
    /// Most episodes saved (those of the lowest seeds of each round).
    #[arg(long, default_value_t = 10, value_name = "K")]
    pub save_max: usize,
}

impl SaveArgs {
    /// A saver when `--save-episodes` was given.
    pub fn saver(&self, source: &str, policy: &str) -> Result<Option<EpisodeSaver>> {
        match &self.save_episodes {
            None => Ok(None),
            Some(dir) => Ok(Some(EpisodeSaver::new(dir, self.save_max, source, policy)?)),
        }
    }
}

/// Writes finished episodes into a folder, up to a maximum.
pub struct EpisodeSaver {
    dir: PathBuf,
    max: usize,
    saved: Vec<PathBuf>,
    source: String,
    policy: String,
}

impl EpisodeSaver {
    /// Saves up to `max` episodes into `dir` (created), labelled with the
    /// writing command and the policy.
    pub fn new(dir: &Path, max: usize, source: &str, policy: &str) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            max,
            saved: Vec::new(),
            source: source.to_string(),
            policy: policy.to_string(),
        })
    }

    /// Episodes still to save.
    pub fn remaining(&self) -> usize {
        self.max.saturating_sub(self.saved.len())
    }

    /// The files written so far.
    pub fn saved(&self) -> &[PathBuf] {
        &self.saved
    }

    fn save(&mut self, tape: Tape, summary: EpisodeInfo) -> std::io::Result<()> {
        if self.remaining() == 0 {
            return Ok(());
        }
        // `oracle:checkpoints/x` -> `oracle`: the kind names the file.
        let kind: String = self
            .policy
            .split(':')
            .next()
            .unwrap_or("policy")
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let task = tape.scene.task_name();
        let name = format!("{task}-{kind}-seed{}{REPLAY_SUFFIX}", tape.scene.seed);
        let path = self.dir.join(name);
        let header = ReplayHeader {
            format: REPLAY_FORMAT.into(),
            version: REPLAY_VERSION,
            source: self.source.clone(),
            policy: self.policy.clone(),
            frames: tape.frames.len(),
            summary,
            scene: tape.scene,
        };
        replay::write(&path, &header, &tape.frames)?;
        self.saved.push(path);
        Ok(())
    }
}

trait TaskName {
    fn task_name(&self) -> &'static str;
}

impl TaskName for Scene {
    fn task_name(&self) -> &'static str {
        use codimad_server::http::viewer::frame::TaskScene;
        match self.task {
            TaskScene::Coverage { .. } => "coverage",
            TaskScene::Pursuit { .. } => "pursuit",
            TaskScene::Box { .. } => "box",
        }
    }
}

/// One episode being recorded.
struct Tape {
    scene: Scene,
    frames: Vec<ReplayFrame>,
}

impl Tape {
    fn start(batch: &VecEnv, e: usize) -> Self {
        let mut t = Self {
            scene: Scene::of(&batch.envs()[e]),
            frames: Vec::new(),
        };
        t.capture(batch, e, 0.0);
        t
    }

    fn capture(&mut self, batch: &VecEnv, e: usize, reward: f32) {
        let n = batch.n_robots();
        let robots: Vec<usize> = (0..n).collect();
        let obs = ObsGrids::of(batch.buffers(), batch.config().views, e, n, &robots);
        self.frames.push(ReplayFrame {
            state: State::of(&batch.envs()[e], reward),
            obs: (!obs.views.is_empty()).then_some(obs),
        });
    }
}

fn io_policy_err(e: std::io::Error) -> codimad_policies::PolicyError {
    codimad_policies::PolicyError::Env(format!("saving an episode: {e}"))
}

/// The in-process same-step batch of the evaluation and recording loops,
/// saving episodes on the way (see the module documentation).
pub struct RecordingEnv<'a> {
    batch: VecEnv,
    reward: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    collisions: Vec<u32>,
    final_info: Vec<Option<EpisodeInfo>>,
    /// The final observations, `[M, N, C, 32, 32]` per view in `View::ALL` order.
    final_views: [Vec<f32>; 4],
    tapes: Vec<Option<Tape>>,
    /// Episodes the loop counts; round r counts envs `0 .. min(M, episodes - r M)`.
    episodes: usize,
    rounds: usize,
    saver: &'a mut EpisodeSaver,
}

impl<'a> RecordingEnv<'a> {
    /// `num_envs` envs of `env` seeded from `seed`, rendering `views` and
    /// the grids, for a loop that runs `episodes` episodes in rounds.
    pub fn new(
        env: &EnvConfig,
        num_envs: usize,
        seed: u64,
        views: ViewSet,
        episodes: usize,
        saver: &'a mut EpisodeSaver,
    ) -> Result<Self> {
        let batch = VecEnv::new(BatchConfig {
            env: env.clone(),
            num_envs,
            seed,
            views: views.union(grid_views()),
            autoreset: AutoresetMode::Disabled,
        })?;
        let m = batch.num_envs();
        let final_views = View::ALL.map(|v| vec![0.0; batch.buffers().view(v).len()]);
        Ok(Self {
            batch,
            reward: vec![0.0; m],
            terminated: vec![false; m],
            truncated: vec![false; m],
            collisions: vec![0; m],
            final_info: vec![None; m],
            final_views,
            tapes: (0..m).map(|_| None).collect(),
            episodes,
            rounds: 0,
            saver,
        })
    }
}

impl TrainEnv for RecordingEnv<'_> {
    fn num_envs(&self) -> usize {
        self.batch.num_envs()
    }
    fn n_robots(&self) -> usize {
        self.batch.n_robots()
    }
    fn state_dim(&self) -> usize {
        self.batch.state_dim()
    }
    fn reset(&mut self, seed: u64) -> PolicyResult<()> {
        self.batch.reset_seeded(seed)?;
        let m = self.batch.num_envs();
        self.reward.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.collisions.fill(0);
        self.final_info.fill(None);
        // Record the counted envs of this round, lowest seeds first.
        let counted = m.min(self.episodes.saturating_sub(self.rounds * m));
        let k = counted.min(self.saver.remaining());
        for (e, tape) in self.tapes.iter_mut().enumerate() {
            *tape = (e < k).then(|| Tape::start(&self.batch, e));
        }
        self.rounds += 1;
        Ok(())
    }
    fn step(&mut self, actions: &[f32]) -> PolicyResult<()> {
        // No env is done here: ended ones were reset at the end of the last step.
        self.batch.step(actions)?;
        let b = self.batch.buffers();
        self.reward.copy_from_slice(&b.reward);
        self.terminated.copy_from_slice(&b.terminated);
        self.truncated.copy_from_slice(&b.truncated);
        self.collisions.copy_from_slice(&b.collisions);
        self.final_info.copy_from_slice(self.batch.final_info());
        let m = self.batch.num_envs();
        let ended: Vec<bool> = (0..m).map(|e| self.final_info[e].is_some()).collect();
        for e in 0..m {
            if let Some(tape) = &mut self.tapes[e] {
                tape.capture(&self.batch, e, self.reward[e]);
            }
            if let Some(info) = self.final_info[e] {
                if let Some(tape) = self.tapes[e].take() {
                    self.saver.save(tape, info).map_err(io_policy_err)?;
                }
            }
        }
        if ended.iter().any(|&d| d) {
            // Same-step autoreset: keep the final observations, then reset
            // the ended envs from their own generators, as `VecEnv` does.
            for (k, v) in View::ALL.into_iter().enumerate() {
                let buf = self.batch.buffers().view(v);
                if buf.is_empty() {
                    continue;
                }
                let per = buf.len() / m;
                for e in (0..m).filter(|&e| ended[e]) {
                    self.final_views[k][e * per..(e + 1) * per]
                        .copy_from_slice(&buf[e * per..(e + 1) * per]);
                }
            }
            self.batch.reset(None, Some(&ended))?;
        }
        Ok(())
    }
    fn view(&self, v: View) -> &[f32] {
        self.batch.buffers().view(v)
    }
    fn final_view(&self, v: View) -> &[f32] {
        &self.final_views[v as usize]
    }
    fn reward(&self) -> &[f32] {
        &self.reward
    }
    fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    fn truncated(&self) -> &[bool] {
        &self.truncated
    }
    fn collisions(&self) -> &[u32] {
        &self.collisions
    }
    fn final_info(&self) -> &[Option<EpisodeInfo>] {
        &self.final_info
    }
}

/// `codimad_sim::rollout_team` (same batches, seeds, teams and infos)
/// that also saves the first episode of the lowest-seeded envs.
pub fn rollout_team_saving(
    env: &EnvConfig,
    team: TeamKind,
    episodes: usize,
    seed: u64,
    batch: usize,
    saver: &mut EpisodeSaver,
    mut progress: impl FnMut(usize),
) -> Result<Vec<EpisodeInfo>> {
    let mut infos = Vec::with_capacity(episodes);
    let mut start = 0;
    while start < episodes {
        let m = batch.min(episodes - start).max(1);
        let first = seed.wrapping_add(start as u64);
        let mut vec = VecEnv::new(BatchConfig {
            env: env.clone(),
            num_envs: m,
            seed: first,
            views: grid_views(),
            autoreset: AutoresetMode::Disabled,
        })?;
        let mut teams: Vec<Box<dyn Team>> = (0..m as u64)
            .map(|i| -> Box<dyn Team> {
                match team {
                    TeamKind::Scripted => Box::new(ScriptedTeam),
                    TeamKind::Random => Box::new(RandomTeam::new(first.wrapping_add(i))),
                }
            })
            .collect();
        let n = vec.n_robots();
        let k = m.min(saver.remaining());
        let mut tapes: Vec<Option<Tape>> = (0..m)
            .map(|e| (e < k).then(|| Tape::start(&vec, e)))
            .collect();
        let mut actions = vec![0.0f32; m * n * 2];
        let mut got: Vec<Option<EpisodeInfo>> = vec![None; m];
        while got.iter().any(Option::is_none) {
            for ((e, t), a) in vec
                .envs()
                .iter()
                .zip(&mut teams)
                .zip(actions.chunks_mut(n * 2))
            {
                if e.is_done() {
                    a.fill(0.0);
                } else {
                    t.act(e, a);
                }
            }
            // As in rollout_team: finished envs restart a throwaway episode.
            let done: Vec<bool> = vec.envs().iter().map(|e| e.is_done()).collect();
            if done.iter().any(|&d| d) {
                vec.reset(None, Some(&done))?;
            }
            vec.step(&actions)?;
            for i in 0..m {
                if got[i].is_some() {
                    continue;
                }
                if let Some(tape) = &mut tapes[i] {
                    tape.capture(&vec, i, vec.buffers().reward[i]);
                }
                if let Some(info) = vec.final_info()[i] {
                    got[i] = Some(info);
                    progress(1);
                    if let Some(tape) = tapes[i].take() {
                        saver.save(tape, info).context("saving an episode")?;
                    }
                }
            }
        }
        infos.extend(got.into_iter().flatten());
        start += m;
    }
    Ok(infos)
}
