//! The JSON control messages of the protocol (create a batch, task and
//! server descriptions) and the typed, owned form of reset and step results.
//!
//! They are shared by the server and the Rust client so both read the same
//! field names; `docs/protocol.md` is their written form.

use codimad_sim::{
    AutoresetMode, BatchConfig, EnvConfig, EpisodeInfo, TaskKind, VecEnv, View, ViewSet, CELLS,
    GRID,
};

use crate::error::{ApiError, ApiResult, ErrorCode};
use serde::{Deserialize, Serialize};

/// The protocol version served under `/v1`.
pub const PROTOCOL_VERSION: u32 = 1;

/// Body of `POST /v1/sessions`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateBatch {
    /// Task name: `coverage`, `pursuit` or `box`.
    pub task: String,
    /// Overrides merged into the task's default config (JSON object or null).
    #[serde(default)]
    pub config: serde_json::Value,
    /// M, the number of envs.
    pub num_envs: usize,
    /// N, the team size; shorthand for `config.common.n_robots`.
    #[serde(default)]
    pub n_robots: Option<usize>,
    /// Env `i` starts from seed `seed + i`.
    #[serde(default)]
    pub seed: u64,
    /// Views to render (default: `["student"]`).
    #[serde(default = "default_views")]
    pub views: Vec<View>,
    /// Autoreset mode (default `next_step`).
    #[serde(default)]
    pub autoreset: AutoresetMode,
    /// How the grid views travel in safetensors bodies (default `f32`; left
    /// out of the JSON when `f32`, so that servers older than the field
    /// still take the request).
    #[serde(default, skip_serializing_if = "ObsEncoding::is_f32")]
    pub obs_encoding: ObsEncoding,
}

/// How a session's grid views travel in safetensors bodies, chosen at
/// creation. Decoded, both give the same `f32` bits (docs/protocol.md,
/// "Observation encodings"); JSON bodies always carry `f32` lists.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObsEncoding {
    /// One little-endian `f32` tensor per view.
    #[default]
    F32,
    /// Exact per-plane packing ([`crate::pack`]): binary planes as bits,
    /// {0, 0.5, 1} planes in 2 bits, the ego-velocity field as its two
    /// scalars, `state` as `f32`.
    Packed,
}

impl ObsEncoding {
    /// Whether this is the default, `f32`.
    pub fn is_f32(&self) -> bool {
        *self == ObsEncoding::F32
    }

    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            ObsEncoding::F32 => "f32",
            ObsEncoding::Packed => "packed",
        }
    }
}

fn default_views() -> Vec<View> {
    vec![View::Student]
}

impl CreateBatch {
    /// A request with the defaults for everything but the task and M.
    pub fn new(task: TaskKind, num_envs: usize) -> Self {
        Self {
            task: task.name().to_string(),
            config: serde_json::Value::Null,
            num_envs,
            n_robots: None,
            seed: 0,
            views: default_views(),
            autoreset: AutoresetMode::NextStep,
            obs_encoding: ObsEncoding::F32,
        }
    }
}

impl CreateBatch {
    /// The validated batch config this request asks for (task, overrides,
    /// `n_robots` shorthand); server limits are checked elsewhere.
    pub fn batch_config(&self) -> ApiResult<BatchConfig> {
        let kind: TaskKind = self.task.parse()?;
        let mut overrides = self.config.clone();
        if let Some(n) = self.n_robots {
            if overrides.is_null() {
                overrides = serde_json::json!({});
            }
            let common = overrides
                .as_object_mut()
                .map(|o| o.entry("common").or_insert_with(|| serde_json::json!({})))
                .and_then(|c| c.as_object_mut())
                .ok_or_else(|| {
                    ApiError::new(
                        ErrorCode::InvalidConfig,
                        "config and config.common must be JSON objects",
                    )
                })?;
            common.insert("n_robots".into(), serde_json::json!(n));
        }
        Ok(BatchConfig {
            env: EnvConfig::with_overrides(kind, &overrides)?,
            num_envs: self.num_envs,
            seed: self.seed,
            views: ViewSet::of(&self.views),
            autoreset: self.autoreset,
        })
    }
}

/// Shape and dtype of one observation view, batch dimensions included.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ViewSpec {
    /// The view's wire name.
    pub name: View,
    /// `[M, N, C, 32, 32]` for grids, `[M, S]` for `state`.
    pub shape: Vec<usize>,
    /// Always `"f32"`.
    pub dtype: String,
}

impl ViewSpec {
    /// The spec of `view` for a batch of `m` envs of `n` robots and state size `s`.
    pub fn new(view: View, m: usize, n: usize, s: usize) -> Self {
        let shape = match view {
            View::State => vec![m, s],
            v => vec![m, n, v.channels(), GRID, GRID],
        };
        Self {
            name: view,
            shape,
            dtype: "f32".into(),
        }
    }
}

/// A box space `[low, high]^shape`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxSpace {
    /// Lower bound of every component.
    pub low: f32,
    /// Upper bound of every component.
    pub high: f32,
    /// The shape.
    pub shape: Vec<usize>,
    /// Always `"f32"`.
    pub dtype: String,
}

impl BoxSpace {
    /// The velocity command space `[-v, v]^shape`.
    pub fn velocity(max_speed: f32, shape: Vec<usize>) -> Self {
        Self {
            low: -max_speed,
            high: max_speed,
            shape,
            dtype: "f32".into(),
        }
    }
}

/// One entry of `GET /v1/tasks`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskInfo {
    /// The task name to pass to `POST /v1/sessions`.
    pub name: String,
    /// Name of the episode metric in `final_info`.
    pub metric: String,
    /// Per-robot action space with the default config: box `[-max_speed, max_speed]^2`.
    pub action_space: BoxSpace,
    /// Per-env view shapes with the default config (`[N, C, 32, 32]`, `[S]`).
    pub views: Vec<ViewSpec>,
    /// The full default config; any subset of it is a valid override.
    pub default_config: EnvConfig,
}

/// Answer of `POST /v1/sessions` and `GET /v1/sessions/{id}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchInfo {
    /// Opaque id of the session, used in every later path.
    pub session_id: String,
    /// The task name.
    pub task: String,
    /// M.
    pub num_envs: usize,
    /// N.
    pub n_robots: usize,
    /// Length S of the `state` vector.
    pub state_dim: usize,
    /// The autoreset mode.
    pub autoreset: AutoresetMode,
    /// Action space of a whole step: `[M, N, 2]` in `[-max_speed, max_speed]`.
    pub action_space: BoxSpace,
    /// The rendered views with their batch shapes.
    pub views: Vec<ViewSpec>,
    /// The full, validated config of every env.
    pub config: EnvConfig,
    /// The seed of env 0 at creation.
    pub seed: u64,
    /// How the grid views travel in safetensors bodies.
    #[serde(default)]
    pub obs_encoding: ObsEncoding,
}

impl BatchInfo {
    /// The description of a live batch.
    pub fn of(session_id: String, env: &VecEnv) -> Self {
        let cfg = env.config();
        let (m, n, s) = (env.num_envs(), cfg.env.common.n_robots, env.state_dim());
        Self {
            session_id,
            task: cfg.env.kind().name().into(),
            num_envs: m,
            n_robots: n,
            state_dim: s,
            autoreset: cfg.autoreset,
            action_space: BoxSpace::velocity(cfg.env.common.max_speed, vec![m, n, 2]),
            views: cfg
                .views
                .iter()
                .map(|v| ViewSpec::new(v, m, n, s))
                .collect(),
            config: cfg.env.clone(),
            seed: cfg.seed,
            obs_encoding: ObsEncoding::F32,
        }
    }
}

/// The server's limits as reported by `GET /v1/info`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LimitsInfo {
    /// Most envs in one batch.
    pub max_envs_per_batch: usize,
    /// Most sessions at once.
    pub max_sessions: usize,
    /// Largest request body in bytes.
    pub max_body_bytes: usize,
    /// Seconds of inactivity after which a session is closed.
    pub idle_ttl_s: u64,
    /// Seconds after which a request fails with `timeout`.
    pub request_timeout_s: u64,
}

/// Answer of `GET /v1/info`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServerInfo {
    /// Always `"codimad"`.
    pub name: String,
    /// The server's crate version.
    pub version: String,
    /// [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// A random id of this server process.
    pub server_id: String,
    /// Served task names.
    pub tasks: Vec<String>,
    /// Live sessions.
    pub sessions: usize,
    /// Seconds since start.
    pub uptime_s: u64,
    /// The limits in force.
    pub limits: LimitsInfo,
    /// Body encodings understood, as media types.
    pub formats: Vec<String>,
}

/// Body of a reset request (every field optional).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetRequest {
    /// New seed of every env (length M); absent: each env draws its own.
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
    /// Which envs to reset (length M); absent: all.
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

/// A dense f32 array with its shape.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Tensor {
    /// The shape, outermost first.
    pub shape: Vec<usize>,
    /// Row-major data, `shape.iter().product()` values.
    pub data: Vec<f32>,
}

/// Observations by view, in wire order (`oracle_local`, `oracle_global`,
/// `student`, `state`), only the rendered views.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// The views and their arrays.
    pub views: Vec<(View, Tensor)>,
}

impl Tensor {
    /// The data as a zero-copy array of [`Self::shape`] (`None` when the
    /// shape does not match the data's length).
    pub fn array(&self) -> Option<ndarray::ArrayViewD<'_, f32>> {
        ndarray::ArrayViewD::from_shape(ndarray::IxDyn(&self.shape), &self.data).ok()
    }
}

impl Observation {
    /// The array of one view, if it was rendered.
    pub fn get(&self, view: View) -> Option<&Tensor> {
        self.views.iter().find(|(v, _)| *v == view).map(|(_, t)| t)
    }

    /// One view as a zero-copy array: `[M, N, C, 32, 32]` for the grids,
    /// `[M, S]` for the state (`None` when it was not rendered).
    pub fn array(&self, view: View) -> Option<ndarray::ArrayViewD<'_, f32>> {
        self.get(view)?.array()
    }

    /// A grid view as a typed `[M, N, C, 32, 32]` array (`None` for the
    /// state or a view not rendered).
    pub fn grid(&self, view: View) -> Option<ndarray::ArrayView5<'_, f32>> {
        self.array(view)?.into_dimensionality::<ndarray::Ix5>().ok()
    }

    /// Whether no view is present.
    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }
}

/// What a step returns, owned.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StepOutput {
    /// Observations after the step (after the reset in `same_step` mode).
    pub obs: Observation,
    /// `[M]` team rewards.
    pub reward: Vec<f32>,
    /// `[M]` termination flags.
    pub terminated: Vec<bool>,
    /// `[M]` truncation flags.
    pub truncated: Vec<bool>,
    /// `[M]` collision starts in the step.
    pub collisions: Vec<u32>,
    /// `[M]` the summary of every episode that ended in this step.
    pub final_info: Vec<Option<EpisodeInfo>>,
    /// `same_step` mode, when an episode ended: the final observations
    /// (rows of envs that did not end are zero). Empty otherwise.
    pub final_obs: Observation,
}

/// Elements per env of one view.
pub fn per_env(view: View, n: usize, s: usize) -> usize {
    match view {
        View::State => s,
        v => n * v.channels() * CELLS,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensors_are_arrays_of_their_shape_or_none() {
        let t = Tensor {
            shape: vec![2, 1, 4, 32, 32],
            data: (0..2 * 4 * 1024).map(|i| i as f32).collect(),
        };
        let a = t.array().expect("shape fits");
        assert_eq!(a.shape(), &[2, 1, 4, 32, 32]);
        assert_eq!(
            a[[1, 0, 2, 3, 4].as_slice()],
            (((4 + 2) * 32 + 3) * 32 + 4) as f32
        );
        let obs = Observation {
            views: vec![(View::Student, t.clone())],
        };
        assert_eq!(
            obs.grid(View::Student).map(|g| g.dim()),
            Some((2, 1, 4, 32, 32))
        );
        assert!(obs.array(View::State).is_none());
        let short = Tensor {
            shape: vec![2, 3],
            data: vec![0.0; 5],
        };
        assert!(short.array().is_none(), "6 cells, 5 values");
        let state = Observation {
            views: vec![(
                View::State,
                Tensor {
                    shape: vec![2, 3],
                    data: vec![0.0; 6],
                },
            )],
        };
        assert!(state.grid(View::State).is_none(), "a state is no grid");
    }
}
