//! Whole-episode rollouts of a [`Team`] over many seeds, batched; used by
//! `codimad rollout` and by the solvability tests.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::batch::{AutoresetMode, BatchConfig, VecEnv};
use crate::config::EnvConfig;
use crate::env::EpisodeInfo;
use crate::error::SimResult;
use crate::obs::ViewSet;
use crate::scripted::{RandomTeam, ScriptedTeam, Team};

/// Which hand-written team to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TeamKind {
    /// The task's heuristic.
    Scripted,
    /// Uniform random commands.
    Random,
}

/// A hand-written team with its settings: what [`rollout_team`] runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeamSpec {
    /// Which team.
    pub kind: TeamKind,
    /// The scripted team's settings (used when `kind` is
    /// [`TeamKind::Scripted`]).
    pub scripted: ScriptedTeam,
}

impl TeamSpec {
    /// The team for the env seeded `seed` (the random team's own seed).
    pub fn team(self, seed: u64) -> Box<dyn Team> {
        match self.kind {
            TeamKind::Scripted => Box::new(self.scripted),
            TeamKind::Random => Box::new(RandomTeam::new(seed)),
        }
    }
}

impl From<TeamKind> for TeamSpec {
    /// The team of that kind with the default settings.
    fn from(kind: TeamKind) -> Self {
        Self {
            kind,
            scripted: ScriptedTeam::default(),
        }
    }
}

impl std::str::FromStr for TeamKind {
    type Err = crate::SimError;
    fn from_str(s: &str) -> Result<Self, crate::SimError> {
        match s {
            "scripted" => Ok(Self::Scripted),
            "random" => Ok(Self::Random),
            o => Err(crate::SimError::UnknownName {
                what: "team",
                name: o.to_string(),
                expected: "scripted or random",
            }),
        }
    }
}

/// Aggregate of a set of episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutSummary {
    /// Episodes run.
    pub episodes: usize,
    /// Mean task metric (coverage %, capture %, success %).
    pub metric_mean: f64,
    /// Standard deviation of the per-episode metric.
    pub metric_std: f64,
    /// Share of successful episodes, in %.
    pub success_rate: f64,
    /// Mean collisions per episode.
    pub collisions_mean: f64,
    /// Mean episode length.
    pub length_mean: f64,
    /// Mean episode return.
    pub return_mean: f64,
}

impl RolloutSummary {
    /// Aggregates episode infos.
    pub fn from_infos(infos: &[EpisodeInfo]) -> Self {
        let n = infos.len().max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeInfo) -> f64| infos.iter().map(f).sum::<f64>() / n;
        let metric_mean = mean(&|i| i.metric as f64);
        let var = mean(&|i| (i.metric as f64 - metric_mean).powi(2));
        Self {
            episodes: infos.len(),
            metric_mean,
            metric_std: var.sqrt(),
            success_rate: 100.0 * mean(&|i| i.success as u8 as f64),
            collisions_mean: mean(&|i| i.collisions as f64),
            length_mean: mean(&|i| i.length as f64),
            return_mean: mean(&|i| i.episode_return as f64),
        }
    }
}

/// Runs `episodes` episodes (seeds `seed`, `seed + 1`, ...) of `team` in
/// batches of up to `batch` envs; returns one info per episode in seed order.
pub fn rollout_team(
    env: &EnvConfig,
    team: TeamSpec,
    episodes: usize,
    seed: u64,
    batch: usize,
    mut progress: impl FnMut(usize),
) -> SimResult<Vec<EpisodeInfo>> {
    let mut infos = Vec::with_capacity(episodes);
    let mut start = 0;
    while start < episodes {
        let m = batch.min(episodes - start).max(1);
        let first = seed.wrapping_add(start as u64);
        let mut vec = VecEnv::new(BatchConfig {
            env: env.clone(),
            num_envs: m,
            seed: first,
            views: ViewSet::NONE,
            autoreset: AutoresetMode::Disabled,
        })?;
        let mut teams: Vec<Box<dyn Team>> = (0..m as u64)
            .map(|i| team.team(first.wrapping_add(i)))
            .collect();
        let n = vec.n_robots();
        let mut actions = vec![0.0f32; m * n * 2];
        let mut got: Vec<Option<EpisodeInfo>> = vec![None; m];
        while got.iter().any(Option::is_none) {
            vec.envs()
                .par_iter()
                .zip(teams.par_iter_mut())
                .zip(actions.par_chunks_mut(n * 2))
                .for_each(|((e, t), a)| {
                    if e.is_done() {
                        a.fill(0.0);
                    } else {
                        t.act(e, a);
                    }
                });
            // Finished envs stay finished: reset them to a throwaway episode
            // so the batch can keep stepping the others (Disabled mode).
            let done: Vec<bool> = vec.envs().iter().map(|e| e.is_done()).collect();
            if done.iter().any(|&d| d) {
                vec.reset(None, Some(&done))?;
            }
            vec.step(&actions)?;
            for (i, info) in vec.final_info().iter().enumerate() {
                if got[i].is_none() {
                    if let Some(info) = info {
                        got[i] = Some(*info);
                        progress(1);
                    }
                }
            }
        }
        infos.extend(got.into_iter().flatten());
        start += m;
    }
    Ok(infos)
}
