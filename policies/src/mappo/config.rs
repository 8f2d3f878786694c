//! MAPPO hyperparameters with named presets.

use serde::{Deserialize, Serialize};

use crate::nn::EncoderConfig;

/// Which actor: the privileged oracle or the local baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorKind {
    /// Dual-branch actor on the oracle's local (2 ch) and global (3 ch) streams.
    Oracle,
    /// Single-branch actor on the 4-channel student view (MAPPO-Local).
    Local,
}

impl ActorKind {
    /// The name `FromStr` reads: `oracle` or `local`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Oracle => "oracle",
            Self::Local => "local",
        }
    }
}

impl std::str::FromStr for ActorKind {
    type Err = crate::PolicyError;
    fn from_str(s: &str) -> Result<Self, crate::PolicyError> {
        match s {
            "oracle" => Ok(Self::Oracle),
            "local" | "mappo-local" => Ok(Self::Local),
            o => Err(crate::PolicyError::Config(format!(
                "unknown actor `{o}` (oracle or local)"
            ))),
        }
    }
}

/// Every MAPPO hyperparameter (defaults = the `cpu` preset).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MappoConfig {
    /// Envs stepped together during collection.
    pub num_envs: usize,
    /// Steps per env per iteration (a multiple of `chunk_len`).
    pub rollout_len: usize,
    /// Training budget in env steps.
    pub total_env_steps: u64,
    /// Discount.
    pub gamma: f32,
    /// GAE lambda.
    pub gae_lambda: f32,
    /// PPO ratio clip.
    pub clip: f32,
    /// Value clip (in normalised value units).
    pub value_clip: f32,
    /// PPO epochs per iteration.
    pub ppo_epochs: usize,
    /// Mini-batches per epoch.
    pub num_mini_batch: usize,
    /// BPTT chunk length.
    pub chunk_len: usize,
    /// Actor learning rate (Adam).
    pub actor_lr: f64,
    /// Critic learning rate (Adam).
    pub critic_lr: f64,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Entropy bonus.
    pub entropy_coef: f32,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Huber loss delta.
    pub huber_delta: f32,
    /// Running value normalisation (ValueNorm of the reference code).
    pub value_norm: bool,
    /// Initial log standard deviation of the Gaussian (normalised actions).
    pub init_log_std: f32,
    /// Image encoder.
    pub encoder: EncoderConfig,
    /// Oracle only: also encode the global stream re-centred on the robot
    /// (a third branch; see `docs/mappo.md`). Checkpoints written before it
    /// existed load without it.
    #[serde(default)]
    pub ego_global: bool,
    /// Oracle only: also feed the actor the global state vector, reordered
    /// so that the robot's own entries come first, with its teammates'
    /// offsets (a fourth, MLP branch; see `docs/mappo.md`). On for the box
    /// task in every preset ([`MappoConfig::preset_for`]); checkpoints
    /// written before it existed load without it.
    #[serde(default)]
    pub state_input: bool,
    /// Warm start: the first this many iterations follow the task's
    /// scripted team (`codimad_sim::ScriptedTeam`, which reads the
    /// privileged simulation state) instead of sampling the actor. The
    /// actor learns the team's actions by regression (the mean squared
    /// error of its Gaussian mean; its log standard deviation is left
    /// alone), the critic learns the team's returns, and PPO takes over
    /// from there (docs/mappo.md, "Warm start from the scripted team").
    /// They count in `total_env_steps`. 0 (every preset): no warm start.
    /// Needs the in-process backend.
    #[serde(default)]
    pub demo_iterations: usize,
    /// The scripted team's clearance during the warm start
    /// (`ScriptedTeam::new`; the team's default 0.5 unless set).
    #[serde(default = "default_demo_clearance")]
    pub demo_clearance: f32,
    /// GRU width.
    pub gru_hidden: usize,
    /// Critic MLP width.
    pub critic_hidden: usize,
    /// Evaluate (deterministically) every this many iterations (0: only at the end).
    pub eval_every: usize,
    /// Episodes per evaluation.
    pub eval_episodes: usize,
    /// Checkpoint every this many iterations.
    pub checkpoint_every: usize,
}

impl Default for MappoConfig {
    fn default() -> Self {
        Self {
            num_envs: 32,
            rollout_len: 50,
            total_env_steps: 1_000_000,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            value_clip: 0.2,
            ppo_epochs: 5,
            num_mini_batch: 2,
            chunk_len: 10,
            actor_lr: 5e-4,
            critic_lr: 5e-4,
            adam_eps: 1e-5,
            entropy_coef: 0.01,
            max_grad_norm: 10.0,
            huber_delta: 10.0,
            value_norm: true,
            init_log_std: -0.5,
            encoder: EncoderConfig::default(),
            ego_global: true,
            state_input: false,
            demo_iterations: 0,
            demo_clearance: default_demo_clearance(),
            gru_hidden: 128,
            critic_hidden: 128,
            eval_every: 50,
            eval_episodes: 200,
            checkpoint_every: 25,
        }
    }
}

fn default_demo_clearance() -> f32 {
    codimad_sim::ScriptedTeam::DEFAULT_CLEARANCE
}

impl MappoConfig {
    /// This config with the network's shape taken from `saved`: the
    /// encoder, `ego_global`, `state_input`, `gru_hidden` and
    /// `critic_hidden`, which the weights of a checkpoint fix. A resumed run
    /// trains with its command's hyperparameters on the checkpoint's network,
    /// and writes that network's shape into its `model.json`.
    pub fn with_network_of(&self, saved: &MappoConfig) -> MappoConfig {
        MappoConfig {
            encoder: saved.encoder.clone(),
            ego_global: saved.ego_global,
            state_input: saved.state_input,
            gru_hidden: saved.gru_hidden,
            critic_hidden: saved.critic_hidden,
            ..self.clone()
        }
    }

    /// The scripted team of the warm start, when there is one
    /// (`demo_iterations > 0`); refuses a clearance `ScriptedTeam::new`
    /// refuses.
    pub fn demo_team(&self) -> Result<Option<codimad_sim::ScriptedTeam>, crate::PolicyError> {
        if self.demo_iterations == 0 {
            return Ok(None);
        }
        codimad_sim::ScriptedTeam::new(self.demo_clearance)
            .map(Some)
            .map_err(|e| crate::PolicyError::Config(format!("demo_clearance: {e}")))
    }

    /// A named preset: `cpu` (the default, about 1M env steps), `demo`
    /// (a few minutes), `paper` (5M env steps, the paper's budget).
    pub fn preset(name: &str) -> Result<Self, crate::PolicyError> {
        let base = Self::default();
        match name {
            "cpu" => Ok(base),
            "demo" => Ok(Self {
                total_env_steps: 60_000,
                eval_every: 0,
                eval_episodes: 64,
                checkpoint_every: 10,
                ..base
            }),
            "paper" => Ok(Self {
                total_env_steps: 5_000_000,
                num_envs: 64,
                ..base
            }),
            o => Err(crate::PolicyError::Config(format!(
                "unknown preset `{o}` (demo, cpu, paper)"
            ))),
        }
    }

    /// The preset `name` as used for `task`: the box oracle also reads the
    /// global state vector (`state_input`). From maps alone it did not learn
    /// to bring two robots to the box within the cpu budget (docs/mappo.md).
    pub fn preset_for(name: &str, task: codimad_sim::TaskKind) -> Result<Self, crate::PolicyError> {
        let mut c = Self::preset(name)?;
        c.state_input = task == codimad_sim::TaskKind::BoxPushing;
        Ok(c)
    }

    /// Checks the values that would make training ill-defined.
    pub fn validate(&self) -> Result<(), crate::PolicyError> {
        self.problems().map_err(crate::PolicyError::Config)?;
        self.demo_team().map(drop)
    }

    fn problems(&self) -> Result<(), String> {
        if self.num_envs == 0 || self.rollout_len == 0 || self.chunk_len == 0 {
            return Err("num_envs, rollout_len and chunk_len must be positive".into());
        }
        if !self.rollout_len.is_multiple_of(self.chunk_len) {
            return Err(format!(
                "rollout_len ({}) must be a multiple of chunk_len ({})",
                self.rollout_len, self.chunk_len
            ));
        }
        if self.num_mini_batch == 0 || self.ppo_epochs == 0 {
            return Err("ppo_epochs and num_mini_batch must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return Err("gamma and gae_lambda must be in [0, 1]".into());
        }
        if !codimad_sim::GRID.is_multiple_of(self.encoder.patch) {
            return Err("encoder.patch must divide 32".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use codimad_sim::TaskKind;

    #[test]
    fn only_the_box_presets_read_the_state() {
        for name in ["demo", "cpu", "paper"] {
            let base = MappoConfig::preset(name).unwrap();
            for task in [TaskKind::Coverage, TaskKind::Pursuit, TaskKind::BoxPushing] {
                let c = MappoConfig::preset_for(name, task).unwrap();
                assert_eq!(
                    c.state_input,
                    task == TaskKind::BoxPushing,
                    "{name} {task:?}"
                );
                // Nothing else differs from the task-free preset.
                assert_eq!(
                    MappoConfig {
                        state_input: base.state_input,
                        ..c
                    },
                    base
                );
            }
        }
        assert!(MappoConfig::preset_for("huge", TaskKind::BoxPushing).is_err());
    }
}
