//! The MAPPO actor and critic, their observation layouts and checkpoints.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{linear, Init, Linear, VarBuilder, VarMap};
use codimad_sim::{View, CELLS};
use serde::{Deserialize, Serialize};

use crate::error::{io_err, PolicyError, PolicyResult};
use crate::files::{save_vars, write_json_atomic};
use crate::mappo::config::{ActorKind, MappoConfig};
use crate::nn::{init_seeded, GruCell, Mlp, PatchEncoder};

/// How an actor's input is assembled from the env views.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsLayout {
    /// Oracle or local.
    pub kind: ActorKind,
    /// Oracle with `state_input`: the global state length S and the team
    /// size N; the ego-ordered state rides in one extra channel.
    pub state: Option<(usize, usize)>,
}

impl ObsLayout {
    /// The map-only layout of `kind` (what the views depend on).
    pub fn new(kind: ActorKind) -> Self {
        Self { kind, state: None }
    }

    /// The layout of a model: `state` only for an oracle with `state_input`.
    pub fn of(kind: ActorKind, cfg: &MappoConfig, state_dim: usize, n_robots: usize) -> Self {
        let state = (cfg.state_input && kind == ActorKind::Oracle).then_some((state_dim, n_robots));
        Self { kind, state }
    }

    /// Channels of the actor input.
    pub fn channels(self) -> usize {
        let maps = match self.kind {
            ActorKind::Oracle => 5,
            ActorKind::Local => 4,
        };
        maps + self.state.is_some() as usize
    }

    /// Length of the ego-ordered state vector (`S + 2 (N - 1)`), if any.
    pub fn ego_state_len(self) -> Option<usize> {
        self.state.map(|(s, n)| s + 2 * n.saturating_sub(1))
    }

    /// The branches `(first channel, channels)` encoded separately.
    pub fn branches(self) -> Vec<(usize, usize)> {
        match self.kind {
            ActorKind::Oracle => vec![(0, 2), (2, 3)],
            ActorKind::Local => vec![(0, 4)],
        }
    }

    /// Views the env must render for this actor (and the critic's state).
    pub fn views(self) -> codimad_sim::ViewSet {
        match self.kind {
            ActorKind::Oracle => {
                codimad_sim::ViewSet::of(&[View::OracleLocal, View::OracleGlobal, View::State])
            }
            ActorKind::Local => codimad_sim::ViewSet::of(&[View::Student, View::State]),
        }
    }

    /// Writes the actor input `[M * N, C, 32, 32]` (robot-major within each
    /// env) from the view buffers of a batch of `m` envs of `n` robots.
    pub fn assemble(self, env: &crate::envs::WorkerEnv<'_>, out: &mut Vec<f32>) {
        out.clear();
        match self.kind {
            ActorKind::Local => out.extend_from_slice(env.view(View::Student)),
            ActorKind::Oracle => {
                let l = env.view(View::OracleLocal);
                let g = env.view(View::OracleGlobal);
                let n = env.n_robots();
                let state = self.state.map(|(s, _)| (env.view(View::State), s));
                for a in 0..env.num_envs() * n {
                    out.extend_from_slice(&l[a * 2 * CELLS..(a + 1) * 2 * CELLS]);
                    out.extend_from_slice(&g[a * 3 * CELLS..(a + 1) * 3 * CELLS]);
                    if let Some((st, s)) = state {
                        let start = out.len();
                        ego_state(&st[(a / n) * s..(a / n + 1) * s], n, a % n, out);
                        out.resize(start + CELLS, 0.0);
                    }
                }
            }
        }
    }
}

/// Appends robot `ego`'s view of one env's global state (`docs/observations.md`
/// layout `[t, N x (x, y, vx, vy), task part]`): `t`, its own four entries,
/// its teammates' four entries in team order, the task part, then each
/// teammate's position offset `(dx, dy)` from the robot. A robot's input
/// does not depend on its index, so the shared actor sees every robot alike.
pub fn ego_state(state: &[f32], n: usize, ego: usize, out: &mut Vec<f32>) {
    let robot = |i: usize| &state[1 + 4 * i..5 + 4 * i];
    out.push(state[0]);
    out.extend_from_slice(robot(ego));
    for i in (0..n).filter(|&i| i != ego) {
        out.extend_from_slice(robot(i));
    }
    out.extend_from_slice(&state[1 + 4 * n..]);
    let me = robot(ego);
    for i in (0..n).filter(|&i| i != ego) {
        let r = robot(i);
        out.push(r[0] - me[0]);
        out.push(r[1] - me[1]);
    }
}

/// Shared actor: per-branch patch encoders -> fuse -> GRU -> Gaussian mean,
/// with a state-independent log-std.
pub struct Actor {
    branches: Vec<(usize, usize)>,
    encoders: Vec<PatchEncoder>,
    /// Encoder of the re-centred global stream (oracle with `ego_global`).
    ego: Option<PatchEncoder>,
    /// Oracle with `state_input`: (channel, length) of the ego-ordered
    /// state and its one-layer encoder.
    state: Option<(usize, usize, Linear)>,
    fuse: Linear,
    gru: GruCell,
    mean: Linear,
    /// `[2]` log standard deviation in normalised action units.
    pub log_std: Tensor,
}

impl Actor {
    fn new(layout: ObsLayout, cfg: &MappoConfig, vb: VarBuilder) -> PolicyResult<Self> {
        let branches = layout.branches();
        let encoders = branches
            .iter()
            .enumerate()
            .map(|(i, &(_, c))| PatchEncoder::new(c, &cfg.encoder, vb.pp(format!("enc{i}"))))
            .collect::<PolicyResult<Vec<_>>>()?;
        let h = cfg.gru_hidden;
        let ego = if cfg.ego_global && layout.kind == ActorKind::Oracle {
            Some(PatchEncoder::new(3, &cfg.encoder, vb.pp("ego"))?)
        } else {
            None
        };
        let state = match layout.ego_state_len() {
            Some(len) if len > CELLS => {
                return Err(PolicyError::Config(format!(
                    "state_input: the ego-ordered state ({len} values) does not fit one \
                     {CELLS}-cell input channel"
                )))
            }
            Some(len) => Some((
                layout.channels() - 1,
                len,
                linear(len, cfg.encoder.hidden, vb.pp("state"))?,
            )),
            None => None,
        };
        let streams = branches.len() + ego.is_some() as usize + state.is_some() as usize;
        let width = streams * cfg.encoder.hidden;
        Ok(Self {
            fuse: linear(width, h, vb.pp("fuse"))?,
            ego,
            state,
            gru: GruCell::new(h, h, vb.pp("gru"))?,
            mean: linear(h, 2, vb.pp("mean"))?,
            log_std: vb.get_with_hints(2, "log_std", Init::Const(cfg.init_log_std as f64))?,
            branches,
            encoders,
        })
    }

    /// One recurrent step: `obs [B, C, 32, 32]`, `h [B, H]`, `mask [B, 1]`
    /// (0 resets `h`) -> (`mean [B, 2]`, `h' [B, H]`).
    pub fn step(
        &self,
        obs: &Tensor,
        h: &Tensor,
        mask: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let mut feats = self
            .branches
            .iter()
            .zip(&self.encoders)
            .map(|(&(c0, c), e)| e.forward(&obs.narrow(1, c0, c)?))
            .collect::<candle_core::Result<Vec<_>>>()?;
        if let Some(e) = &self.ego {
            feats.push(e.forward(&recentre(&obs.narrow(1, 2, 3)?)?)?);
        }
        if let Some((ch, len, l)) = &self.state {
            let v = obs.narrow(1, *ch, 1)?.flatten_from(1)?.narrow(1, 0, *len)?;
            feats.push(l.forward(&v)?.relu()?);
        }
        let f = if feats.len() == 1 {
            feats[0].clone()
        } else {
            Tensor::cat(&feats, 1)?
        };
        let x = self.fuse.forward(&f)?.relu()?;
        let h2 = self.gru.step(&x, h, mask)?;
        Ok((self.mean.forward(&h2)?, h2))
    }

    /// GRU width.
    pub fn hidden(&self) -> usize {
        self.gru.hidden()
    }
}

/// The oracle's global stream `[B, 3, 32, 32]` (ego heatmap, teammates,
/// task) re-centred on the robot: the cell of the ego heatmap's peak moves
/// to (16, 16). Channel 0 becomes the in-arena mask (1 where the shifted cell
/// lies inside the arena, so walls show), channels 1 and 2 are the shifted
/// teammate and task maps (0 outside the arena). A pure function of the
/// input: no gradient flows through it.
pub fn recentre(g: &Tensor) -> candle_core::Result<Tensor> {
    const G: usize = codimad_sim::GRID;
    let b = g.dim(0)?;
    let v = g.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0.0f32; b * 3 * CELLS];
    for (src, dst) in v
        .chunks_exact(3 * CELLS)
        .zip(out.chunks_exact_mut(3 * CELLS))
    {
        let ego = &src[..CELLS];
        let peak = (0..CELLS).fold(0, |best, k| if ego[k] > ego[best] { k } else { best });
        let (r0, c0) = ((peak / G) as isize, (peak % G) as isize);
        let half = (G / 2) as isize;
        // Destination columns j whose source column j + c0 - half is inside.
        let j0 = (half - c0).max(0) as usize;
        let j1 = (G as isize + half - c0).min(G as isize) as usize;
        let sj0 = (j0 as isize + c0 - half) as usize;
        for i in 0..G {
            let si = i as isize + r0 - half;
            if !(0..G as isize).contains(&si) {
                continue;
            }
            let (d, s) = (i * G + j0, si as usize * G + sj0);
            let w = j1 - j0;
            dst[d..d + w].fill(1.0);
            for ch in 1..3 {
                let o = ch * CELLS;
                dst[o + d..o + d + w].copy_from_slice(&src[o + s..o + s + w]);
            }
        }
    }
    Tensor::from_vec(out, (b, 3, G, G), g.device())
}

/// Centralised critic: MLP on `[global state, one-hot robot id]`.
pub struct Critic {
    mlp: Mlp,
}

impl Critic {
    /// `x [B, S + N]` -> `[B]` (normalised value units).
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.mlp.forward(x)?.squeeze(1)
    }
}

/// Actor and critic with their variables (two var maps: two optimisers).
pub struct MappoModel {
    /// Observation layout of the actor.
    pub layout: ObsLayout,
    /// The actor.
    pub actor: Actor,
    /// The critic.
    pub critic: Critic,
    /// Actor variables.
    pub actor_vars: VarMap,
    /// Critic variables.
    pub critic_vars: VarMap,
    /// Critic input width `S + N`.
    pub critic_in: usize,
    /// Speed that scales the actor's normalised mean into arena units (the
    /// env's `common.max_speed`; set by `train` and `load`).
    pub max_speed: f32,
}

/// The JSON written beside the weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelMeta {
    /// Actor kind.
    pub kind: ActorKind,
    /// Hyperparameters (encoder sizes matter for loading).
    pub config: MappoConfig,
    /// Global state length S.
    pub state_dim: usize,
    /// Team size N.
    pub n_robots: usize,
    /// The env config the model was trained on.
    pub env: codimad_sim::EnvConfig,
}

impl ModelMeta {
    /// The `model.json` of the checkpoint folder `dir`.
    pub fn read(dir: &Path) -> PolicyResult<Self> {
        let path = dir.join("model.json");
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        serde_json::from_str(&text).map_err(|e| PolicyError::BadFile {
            path,
            reason: e.to_string(),
        })
    }
}

impl MappoModel {
    /// A freshly initialised model (weights from `seed`).
    pub fn new(
        kind: ActorKind,
        cfg: &MappoConfig,
        state_dim: usize,
        n_robots: usize,
        seed: u64,
    ) -> PolicyResult<Self> {
        let dev = Device::Cpu;
        let layout = ObsLayout::of(kind, cfg, state_dim, n_robots);
        let actor_vars = VarMap::new();
        let critic_vars = VarMap::new();
        let actor = Actor::new(
            layout,
            cfg,
            VarBuilder::from_varmap(&actor_vars, DType::F32, &dev).pp("actor"),
        )?;
        let critic_in = state_dim + n_robots;
        let critic = Critic {
            mlp: Mlp::new(
                &[critic_in, cfg.critic_hidden, cfg.critic_hidden, 1],
                VarBuilder::from_varmap(&critic_vars, DType::F32, &dev).pp("critic"),
            )?,
        };
        // Small output layers, as in the reference code's gain 0.01 policy head.
        init_seeded(&actor_vars, seed, &[("mean.weight", 0.01)])?;
        init_seeded(&critic_vars, seed ^ 0x00C4_171C, &[])?;
        Ok(Self {
            layout,
            actor,
            critic,
            actor_vars,
            critic_vars,
            critic_in,
            // The default speed until `train` or `load` sets the env's own.
            max_speed: codimad_sim::CommonConfig::default().max_speed,
        })
    }

    /// Writes `actor.safetensors`, `critic.safetensors` and `model.json` into
    /// `dir`, each atomically (temp file + rename).
    pub fn save(&self, dir: &Path, meta: &ModelMeta) -> PolicyResult<()> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        for (name, vm) in [("actor", &self.actor_vars), ("critic", &self.critic_vars)] {
            save_vars(vm, &dir.join(format!("{name}.safetensors")))?;
        }
        write_json_atomic(&dir.join("model.json"), meta)
    }

    /// Loads a model saved by [`MappoModel::save`].
    pub fn load(dir: &Path) -> PolicyResult<(Self, ModelMeta)> {
        let meta = ModelMeta::read(dir)?;
        let mut m = Self::new(meta.kind, &meta.config, meta.state_dim, meta.n_robots, 0)?;
        m.max_speed = meta.env.common.max_speed;
        for (name, vm) in [("actor", &mut m.actor_vars), ("critic", &mut m.critic_vars)] {
            let path = dir.join(format!("{name}.safetensors"));
            if !path.exists() {
                return Err(PolicyError::BadFile {
                    path,
                    reason: "missing".into(),
                });
            }
            vm.load(&path).map_err(|e| PolicyError::BadFile {
                path: path.clone(),
                reason: e.to_string(),
            })?;
        }
        Ok((m, meta))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ego_state_puts_the_robot_first_and_adds_teammate_offsets() {
        // t, three robots (x, y, vx, vy), a two-value task part.
        let st = [
            0.5, 0.1, 0.2, 1.0, 2.0, 0.3, 0.4, 3.0, 4.0, 0.6, 0.9, 5.0, 6.0, 7.0, 8.0,
        ];
        let mut out = Vec::new();
        ego_state(&st, 3, 1, &mut out);
        let want = [
            0.5, 0.3, 0.4, 3.0, 4.0, 0.1, 0.2, 1.0, 2.0, 0.6, 0.9, 5.0, 6.0, 7.0, 8.0, -0.2, -0.2,
            0.3, 0.5,
        ];
        assert_eq!(out.len(), want.len());
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{out:?}");
        }
        let cfg = MappoConfig {
            state_input: true,
            ..MappoConfig::default()
        };
        let layout = ObsLayout::of(ActorKind::Oracle, &cfg, 15, 3);
        assert_eq!(layout.ego_state_len(), Some(19));
        assert_eq!(layout.channels(), 6);
        // A state too long for one channel is refused, not truncated.
        assert!(matches!(
            MappoModel::new(ActorKind::Oracle, &cfg, 2000, 3, 0),
            Err(PolicyError::Config(_))
        ));
        // MAPPO-Local never reads the state, whatever the config says.
        let local = ObsLayout::of(ActorKind::Local, &cfg, 15, 3);
        assert_eq!((local.channels(), local.ego_state_len()), (4, None));
    }

    #[test]
    fn recentre_moves_the_ego_cell_to_the_middle() {
        const G: usize = codimad_sim::GRID;
        let mut g = vec![0.0f32; 2 * 3 * CELLS];
        // Sample 0: robot at (3, 5), a teammate at (4, 7), task at (0, 0).
        g[3 * G + 5] = 1.0;
        g[3 * G + 4] = 0.6;
        g[CELLS + 4 * G + 7] = 1.0;
        g[2 * CELLS] = 0.5;
        // Sample 1: robot at (31, 31), task at (30, 30).
        let s1 = 3 * CELLS;
        g[s1 + 31 * G + 31] = 1.0;
        g[s1 + 2 * CELLS + 30 * G + 30] = 1.0;
        let t = Tensor::from_vec(g, (2, 3, G, G), &Device::Cpu).unwrap();
        let e = recentre(&t)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // Teammate one row down and two columns right of the robot.
        assert_eq!(e[CELLS + 17 * G + 18], 1.0);
        assert_eq!(e[2 * CELLS + (16 - 3) * G + (16 - 5)], 0.5);
        // In-arena mask: rows above row 16 - 3 are outside the arena.
        assert_eq!(e[12 * G + 16], 0.0);
        assert_eq!(e[13 * G + 16], 1.0);
        assert_eq!(e[13 * G + 11], 1.0);
        assert_eq!(e[13 * G + 10], 0.0);
        let masked: f32 = e[..CELLS].iter().sum();
        assert_eq!(masked, ((G - 13) * (G - 11)) as f32);
        // Sample 1: the task cell one up-left of the robot; right and below
        // are outside.
        assert_eq!(e[3 * CELLS + 2 * CELLS + 15 * G + 15], 1.0);
        assert_eq!(e[3 * CELLS + 16 * G + 16], 1.0);
        assert_eq!(e[3 * CELLS + 17 * G + 16], 0.0);
        assert_eq!(e[3 * CELLS + 16 * G + 17], 0.0);
    }
}
