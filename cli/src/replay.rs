//! `--save-episodes DIR [--save-max K]` of `codimad eval` and `codimad
//! record`: whole episodes written as replay files for the viewer (format:
//! `codimad_server::http::viewer::replay`, documented in docs/viewer.md).
//!
//! Saving must not change what is evaluated or recorded. [`RecordingBatch`]
//! is the in-process batch the policies' loops run on, with the same
//! same-step autoreset, seeds and bits as `LocalEnv`; it only adds a look
//! at each env after every step (it steps a batch with autoreset disabled
//! and resets ended envs itself, so the last state of an episode can be
//! saved before the reset). Scripted and random teams get
//! [`rollout_team_saving`], the loop of `codimad_sim::rollout_team` with
//! the same look.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use codimad_client::{BatchInfo, ClientError, ClientResult, EnvBatch, Observation, StepOutput};
use codimad_policies::envs::ClientEnv;
use codimad_server::codec;
use codimad_server::http::viewer::frame::{ObsGrids, Scene, State};
use codimad_server::http::viewer::replay::{
    self, ReplayFrame, ReplayHeader, REPLAY_FORMAT, REPLAY_SUFFIX, REPLAY_VERSION,
};
use codimad_sim::{
    AutoresetMode, BatchConfig, EnvConfig, EpisodeInfo, Team, TeamSpec, VecEnv, View, ViewSet,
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

fn io_client_err(e: std::io::Error) -> ClientError {
    ClientError::Io(std::io::Error::new(
        e.kind(),
        format!("saving an episode: {e}"),
    ))
}

/// The in-process same-step batch of the evaluation and recording loops
/// ([`recording_env`]), saving episodes on the way (see the module
/// documentation): an [`EnvBatch`] like `LocalBatch`, with the same
/// outputs bit for bit.
pub struct RecordingBatch<'a> {
    batch: VecEnv,
    /// The batch's description, in `same_step` mode as its outputs are.
    info: BatchInfo,
    tapes: Vec<Option<Tape>>,
    /// Episodes the loop counts; round r counts envs `0 .. min(M, episodes - r M)`.
    episodes: usize,
    rounds: usize,
    saver: &'a mut EpisodeSaver,
}

/// `num_envs` envs of `env` seeded from `seed`, rendering `views` and the
/// grids, for a loop that runs `episodes` episodes in rounds (each round
/// starts with a reset of the whole batch), as the workers' env.
pub fn recording_env<'a>(
    env: &EnvConfig,
    num_envs: usize,
    seed: u64,
    views: ViewSet,
    episodes: usize,
    saver: &'a mut EpisodeSaver,
) -> Result<ClientEnv<RecordingBatch<'a>>> {
    let batch = RecordingBatch::new(env, num_envs, seed, views, episodes, saver)?;
    let obs = codec::observation(&batch.batch);
    Ok(ClientEnv::at_creation(batch, obs)?)
}

impl<'a> RecordingBatch<'a> {
    fn new(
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
        let mut info = BatchInfo::of("recording".into(), &batch);
        info.autoreset = AutoresetMode::SameStep;
        let m = batch.num_envs();
        Ok(Self {
            batch,
            info,
            tapes: (0..m).map(|_| None).collect(),
            episodes,
            rounds: 0,
            saver,
        })
    }

    /// Starts the tapes of a round: the counted envs, lowest seeds first.
    fn start_round(&mut self) {
        let m = self.batch.num_envs();
        let counted = m.min(self.episodes.saturating_sub(self.rounds * m));
        let k = counted.min(self.saver.remaining());
        for (e, tape) in self.tapes.iter_mut().enumerate() {
            *tape = (e < k).then(|| Tape::start(&self.batch, e));
        }
        self.rounds += 1;
    }

    /// Adds the step to every running tape and saves the ended ones.
    fn capture(&mut self, out: &StepOutput) -> ClientResult<()> {
        for (e, tape) in self.tapes.iter_mut().enumerate() {
            if let Some(t) = tape {
                t.capture(&self.batch, e, out.reward[e]);
            }
            if let Some(info) = out.final_info[e] {
                if let Some(t) = tape.take() {
                    self.saver.save(t, info).map_err(io_client_err)?;
                }
            }
        }
        Ok(())
    }
}

/// `obs` with the rows of envs that did not end zeroed (what a `same_step`
/// batch answers as `final_obs`).
fn ended_rows(mut obs: Observation, ended: &[bool]) -> Observation {
    for (_, t) in &mut obs.views {
        let per = t.data.len() / ended.len().max(1);
        for (row, &done) in t.data.chunks_mut(per.max(1)).zip(ended) {
            if !done {
                row.fill(0.0);
            }
        }
    }
    obs
}

impl EnvBatch for RecordingBatch<'_> {
    fn spec(&self) -> &BatchInfo {
        &self.info
    }

    /// A reset of the whole batch starts a round; a masked one resets the
    /// marked envs and stops their tapes.
    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> ClientResult<Observation> {
        self.batch.reset(seeds, mask)?;
        match mask {
            None => self.start_round(),
            Some(mask) => {
                for (tape, &m) in self.tapes.iter_mut().zip(mask) {
                    if m {
                        *tape = None;
                    }
                }
            }
        }
        Ok(codec::observation(&self.batch))
    }

    fn step(&mut self, actions: &[f32]) -> ClientResult<StepOutput> {
        // No env is done here: ended ones were reset at the end of the last step.
        self.batch.step(actions)?;
        let mut out = codec::step_output(&self.batch);
        // A failed save is reported after the reset, so the batch stays usable.
        let saved = self.capture(&out);
        let ended: Vec<bool> = out.final_info.iter().map(Option::is_some).collect();
        if ended.contains(&true) {
            // Same-step autoreset: keep the final observations, then reset
            // the ended envs from their own generators, as `VecEnv` does.
            out.final_obs = ended_rows(std::mem::take(&mut out.obs), &ended);
            self.batch.reset(None, Some(&ended))?;
            out.obs = codec::observation(&self.batch);
        }
        saved.map(|()| out)
    }
}

/// `codimad_sim::rollout_team` (same batches, seeds, teams and infos)
/// that also saves the first episode of the lowest-seeded envs.
pub fn rollout_team_saving(
    env: &EnvConfig,
    team: TeamSpec,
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
            .map(|i| team.team(first.wrapping_add(i)))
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

#[cfg(test)]
mod tests {
    use super::*;
    use codimad_client::LocalBatch;
    use codimad_sim::TaskKind;

    /// The recording batch answers what the in-process `same_step` batch
    /// answers (equal outputs), across episode ends, while it saves episodes.
    #[test]
    fn recording_batch_answers_as_local_batch() {
        let dir = std::env::temp_dir().join(format!("codimad-recbatch-{}", std::process::id()));
        let mut env = EnvConfig::new(TaskKind::Pursuit);
        env.common.horizon = 7;
        let views = ViewSet::of(&[View::Student, View::State]);
        let (m, seed) = (3, 11);
        let mut saver = EpisodeSaver::new(&dir, 2, "test", "random").unwrap();
        let mut rec = RecordingBatch::new(&env, m, seed, views, 6, &mut saver).unwrap();
        let mut local = LocalBatch::from_config(BatchConfig {
            env: env.clone(),
            num_envs: m,
            seed,
            views: views.union(grid_views()),
            autoreset: AutoresetMode::SameStep,
        })
        .unwrap();
        assert_eq!(rec.spec().autoreset, AutoresetMode::SameStep);
        let seeds: Vec<u64> = (0..m as u64).map(|i| 100 + i).collect();
        assert_eq!(
            rec.reset(Some(&seeds), None).unwrap(),
            local.reset(Some(&seeds), None).unwrap()
        );
        let mut ends = 0;
        for t in 0..20 {
            let actions: Vec<f32> = (0..m * env.common.n_robots * 2)
                .map(|i| ((i * 7 + t * 3) % 11) as f32 - 5.0)
                .collect();
            let (a, b) = (rec.step(&actions).unwrap(), local.step(&actions).unwrap());
            assert_eq!(a, b, "step {t}");
            ends += a.final_info.iter().flatten().count();
        }
        assert!(ends >= 2 * m, "episodes ended: {ends}");
        drop(rec);
        assert_eq!(saver.saved().len(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
