//! Evaluation of any controller (MAPPO actor, student, scripted, random)
//! over whole episodes through a [`WorkerEnv`]: every env contributes its
//! first episode of each round, so short episodes are not over-counted.

use std::borrow::Borrow;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use codimad_sim::{EnvConfig, EpisodeInfo, View, ViewSet, GRID};
use serde::{Deserialize, Serialize};

use crate::envs::{local_env, WorkerEnv};
use crate::error::{PolicyError, PolicyResult};
use crate::mappo::MappoModel;
use crate::student::StudentPolicy;

/// Produces `[M, N, 2]` commands from the current views of a batch.
pub trait Controller {
    /// Views the env must render.
    fn views(&self) -> ViewSet;
    /// Commands for the batch; `reset[i]` marks robots whose episode just started.
    fn act(&mut self, env: &WorkerEnv<'_>, reset: &[bool]) -> PolicyResult<Vec<f32>>;
}

/// A MAPPO actor used deterministically (the Gaussian mean); owns its model
/// or borrows one (`MappoController::new(&model)`, as the trainer does).
pub struct MappoController<M: Borrow<MappoModel> = MappoModel> {
    model: M,
    h: Option<Tensor>,
}

impl MappoController {
    /// Loads a `train-mappo` checkpoint folder.
    pub fn load(dir: &Path) -> PolicyResult<(Self, EnvConfig)> {
        let (model, meta) = MappoModel::load(dir)?;
        Ok((Self::new(model), meta.env))
    }
}

impl<M: Borrow<MappoModel>> MappoController<M> {
    /// A controller with a fresh hidden state.
    pub fn new(model: M) -> Self {
        Self { model, h: None }
    }
}

impl<M: Borrow<MappoModel>> Controller for MappoController<M> {
    fn views(&self) -> ViewSet {
        self.model.borrow().layout.views()
    }
    fn act(&mut self, env: &WorkerEnv<'_>, reset: &[bool]) -> PolicyResult<Vec<f32>> {
        let model = self.model.borrow();
        let dev = Device::Cpu;
        let k = reset.len();
        let h = match &self.h {
            Some(h) if h.dims()[0] == k => h.clone(),
            _ => Tensor::zeros((k, model.actor.hidden()), DType::F32, &dev)?,
        };
        let mut obs = Vec::new();
        model.layout.assemble(env, &mut obs);
        let x = Tensor::from_vec(obs, (k, model.layout.channels(), GRID, GRID), &dev)?;
        let mask: Vec<f32> = reset.iter().map(|&r| if r { 0.0 } else { 1.0 }).collect();
        let (mean, h2) = model
            .actor
            .step(&x, &h, &Tensor::from_vec(mask, (k, 1), &dev)?)?;
        // Detached: otherwise every step's graph stays reachable from the
        // hidden state, and an evaluation's memory grows with its length
        // (the cpu pipeline's coverage evaluation was killed at 22 GiB).
        self.h = Some(h2.detach());
        Ok(mean
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .map(|u| u * model.max_speed)
            .collect())
    }
}

/// A distilled student (its own DDIM noise stream).
pub struct StudentController(pub StudentPolicy);

impl Controller for StudentController {
    fn views(&self) -> ViewSet {
        ViewSet::of(&[View::Student])
    }
    fn act(&mut self, env: &WorkerEnv<'_>, reset: &[bool]) -> PolicyResult<Vec<f32>> {
        self.0.act(env.view(View::Student), reset)
    }
}

/// Runs `episodes` episodes of `ctrl` on `env_cfg` in rounds of `num_envs`
/// in-process envs (seeds `seed + i`); one info per episode, in seed order.
pub fn evaluate_controller(
    ctrl: &mut dyn Controller,
    env_cfg: &EnvConfig,
    episodes: usize,
    num_envs: usize,
    seed: u64,
    progress: &mut dyn FnMut(usize),
) -> PolicyResult<Vec<EpisodeInfo>> {
    let m = num_envs.min(episodes).max(1);
    let mut env = local_env(env_cfg.clone(), m, seed, ctrl.views())?;
    evaluate_on(ctrl, &mut env, episodes, seed, progress)
}

/// [`evaluate_controller`] on a given batch (in-process or remote; it must
/// render `ctrl.views()`): rounds of `env.num_envs()` episodes with seeds
/// `seed + round * M + i`.
pub fn evaluate_on(
    ctrl: &mut dyn Controller,
    env: &mut WorkerEnv<'_>,
    episodes: usize,
    seed: u64,
    progress: &mut dyn FnMut(usize),
) -> PolicyResult<Vec<EpisodeInfo>> {
    let m = env.num_envs();
    let n = env.n_robots();
    let mut infos = Vec::with_capacity(episodes);
    let mut round = 0u64;
    while infos.len() < episodes {
        let this = m.min(episodes - infos.len());
        env.reset(seed.wrapping_add(round * m as u64))?;
        let mut got: Vec<Option<EpisodeInfo>> = vec![None; m];
        let mut reset = vec![true; m * n];
        while got[..this].iter().any(Option::is_none) {
            let act = ctrl.act(&*env, &reset)?;
            if act.len() != m * n * 2 {
                return Err(PolicyError::Env(format!(
                    "controller gave {} values for {m} envs of {n} robots",
                    act.len()
                )));
            }
            env.step(&act)?;
            for e in 0..m {
                reset[e * n..(e + 1) * n].fill(env.ended(e));
                if e < this && got[e].is_none() {
                    if let Some(i) = env.final_info()[e] {
                        got[e] = Some(i);
                        progress(1);
                    }
                }
            }
        }
        infos.extend(got.into_iter().take(this).flatten());
        round += 1;
    }
    Ok(infos)
}

/// Mean and std across seeds of a per-seed figure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    /// Mean across seeds.
    pub mean: f64,
    /// Population std across seeds.
    pub std: f64,
}

impl MeanStd {
    /// Of a list of values.
    pub fn of(xs: &[f64]) -> Self {
        let n = xs.len().max(1) as f64;
        let mean = xs.iter().sum::<f64>() / n;
        Self {
            mean,
            std: (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::local_env;
    use crate::mappo::{ActorKind, MappoConfig, ObsLayout};
    use codimad_sim::{EnvConfig, TaskKind};

    #[test]
    fn the_controller_keeps_no_graph_between_steps() {
        let env_cfg = EnvConfig::new(TaskKind::Pursuit);
        let views = ObsLayout::new(ActorKind::Oracle).views();
        let mut env = local_env(env_cfg.clone(), 2, 0, views).unwrap();
        env.reset(0).unwrap();
        let cfg = MappoConfig::default();
        let state_dim = codimad_sim::Env::state_dim(&env_cfg);
        let model = MappoModel::new(ActorKind::Oracle, &cfg, state_dim, 3, 0).unwrap();
        let mut c = MappoController::new(model);
        let reset = vec![true; 6];
        for _ in 0..3 {
            let a = c.act(&env, &reset).unwrap();
            env.step(&a).unwrap();
        }
        // A hidden state that tracked ops would hold every earlier step's
        // tensors alive (memory growing with the evaluation's length).
        assert!(!c.h.as_ref().unwrap().track_op());
    }
}
