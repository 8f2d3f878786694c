//! Batches of environments stepped together into preallocated buffers, on
//! all cores, with the autoreset modes of Gymnasium 1.x vector envs.

use std::sync::{Arc, OnceLock};

use ndarray::{ArrayView5, ArrayViewD, Ix5, IxDyn};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::bits::{decode_student, StudentBits, StudentForm};
use crate::config::EnvConfig;
use crate::env::{Env, EpisodeInfo};
use crate::error::{SimError, SimResult};
use crate::obs::{View, ViewSet, CELLS, GRID};

/// What happens when an episode ends inside a batch (Gymnasium 1.x names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AutoresetMode {
    /// The ending step returns the final observation; the env resets on the
    /// *next* `step`, which ignores its action and returns the reset
    /// observation with reward 0 and both flags false.
    #[default]
    NextStep,
    /// The ending step resets at once and returns the reset observation; the
    /// final observation and info are kept in `final_*`.
    SameStep,
    /// No automatic reset: stepping a finished env is an error until it is
    /// reset with a mask.
    Disabled,
}

impl std::str::FromStr for AutoresetMode {
    type Err = crate::SimError;
    fn from_str(s: &str) -> Result<Self, crate::SimError> {
        match s {
            "next_step" | "NextStep" => Ok(Self::NextStep),
            "same_step" | "SameStep" => Ok(Self::SameStep),
            "disabled" | "Disabled" => Ok(Self::Disabled),
            o => Err(crate::SimError::UnknownName {
                what: "autoreset mode",
                name: o.to_string(),
                expected: "next_step, same_step, disabled",
            }),
        }
    }
}

/// How to build a batch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchConfig {
    /// The env config shared by every env.
    pub env: EnvConfig,
    /// M, the number of envs.
    pub num_envs: usize,
    /// Env `i` starts from seed `seed + i` (the Gymnasium vector-env convention).
    pub seed: u64,
    /// Which views to render.
    #[serde(with = "viewset_serde")]
    pub views: ViewSet,
    /// The autoreset mode.
    #[serde(default)]
    pub autoreset: AutoresetMode,
}

/// Most envs in one batch.
pub const MAX_ENVS: usize = 4096;

/// Per-batch output buffers, overwritten by every `reset` and `step`.
#[derive(Debug, Clone, Default)]
pub struct Buffers {
    /// `[M, N, 2, 32, 32]` when rendered.
    pub oracle_local: Vec<f32>,
    /// `[M, N, 3, 32, 32]` when rendered.
    pub oracle_global: Vec<f32>,
    /// `[M, N, 4, 32, 32]` when rendered in [`StudentForm::F32`] (empty in
    /// [`StudentForm::Bits`]: read it with [`Self::view`]).
    pub student: Vec<f32>,
    /// `[M * N]` when the student view is rendered in [`StudentForm::Bits`]
    /// (read it with [`Self::student_bits`]).
    student_bits: Vec<StudentBits>,
    /// The `f32` student view decoded from `student_bits`, once something
    /// asks for it after a reset or step.
    student_decoded: OnceLock<Vec<f32>>,
    /// `[M, S]` when rendered.
    pub state: Vec<f32>,
    /// `[M]` team rewards of the last step.
    pub reward: Vec<f32>,
    /// `[M]` termination flags of the last step.
    pub terminated: Vec<bool>,
    /// `[M]` truncation flags of the last step.
    pub truncated: Vec<bool>,
    /// `[M]` collision starts in the last step.
    pub collisions: Vec<u32>,
}

impl Buffers {
    fn new(m: usize, n: usize, s: usize, views: ViewSet, form: StudentForm) -> Self {
        let size = |v: View, per: usize| if views.contains(v) { m * per } else { 0 };
        let (student, bits) = match form {
            StudentForm::F32 => (size(View::Student, n * 4 * CELLS), 0),
            StudentForm::Bits => (0, size(View::Student, n)),
        };
        Self {
            oracle_local: vec![0.0; size(View::OracleLocal, n * 2 * CELLS)],
            oracle_global: vec![0.0; size(View::OracleGlobal, n * 3 * CELLS)],
            student: vec![0.0; student],
            student_bits: vec![StudentBits::default(); bits],
            student_decoded: OnceLock::new(),
            state: vec![0.0; size(View::State, s)],
            reward: vec![0.0; m],
            terminated: vec![false; m],
            truncated: vec![false; m],
            collisions: vec![0; m],
        }
    }

    /// The buffer of one view (empty when it is not rendered). A student
    /// view held in bits is decoded on the first call after a reset or step.
    pub fn view(&self, v: View) -> &[f32] {
        match v {
            View::OracleLocal => &self.oracle_local,
            View::OracleGlobal => &self.oracle_global,
            View::Student if !self.student_bits.is_empty() => self
                .student_decoded
                .get_or_init(|| decode_student(&self.student_bits)),
            View::Student => &self.student,
            View::State => &self.state,
        }
    }

    /// The student view in bits, `[M * N]`, when the batch holds it so.
    pub fn student_bits(&self) -> Option<&[StudentBits]> {
        (!self.student_bits.is_empty()).then_some(self.student_bits.as_slice())
    }

    /// Forgets the decoded student view (before the bits are rewritten).
    fn invalidate(&mut self) {
        self.student_decoded.take();
    }
}

/// A batch of M environments.
pub struct VecEnv {
    cfg: BatchConfig,
    env_cfg: Arc<EnvConfig>,
    envs: Vec<Env>,
    /// NextStep mode: this env resets on the next step.
    pending_reset: Vec<bool>,
    state_dim: usize,
    out: Buffers,
    /// SameStep mode: the observation before the reset, where an episode ended.
    final_obs: Buffers,
    /// How the student view is held.
    form: StudentForm,
    /// Info of every episode that ended in the last step (all modes).
    final_info: Vec<Option<EpisodeInfo>>,
}

/// Per-env mutable slices of a [`Buffers`].
struct Slot<'a> {
    ol: &'a mut [f32],
    og: &'a mut [f32],
    st: &'a mut [f32],
    bits: &'a mut [StudentBits],
    state: &'a mut [f32],
}

fn split<T>(buf: &mut [T], m: usize) -> Vec<&mut [T]> {
    if buf.is_empty() {
        (0..m).map(|_| <&mut [T]>::default()).collect()
    } else {
        let per = buf.len() / m;
        buf.chunks_mut(per).collect()
    }
}

fn slots(b: &mut Buffers, m: usize) -> Vec<Slot<'_>> {
    b.invalidate();
    let ol = split(&mut b.oracle_local, m);
    let og = split(&mut b.oracle_global, m);
    let st = split(&mut b.student, m);
    let bits = split(&mut b.student_bits, m);
    let state = split(&mut b.state, m);
    ol.into_iter()
        .zip(og)
        .zip(st)
        .zip(bits)
        .zip(state)
        .map(|((((ol, og), st), bits), state)| Slot {
            ol,
            og,
            st,
            bits,
            state,
        })
        .collect()
}

fn render(env: &Env, mut views: ViewSet, slot: &mut Slot<'_>) {
    if views.contains(View::Student) && !slot.bits.is_empty() {
        for (i, b) in slot.bits.iter_mut().enumerate() {
            env.render_student_bits(i, b);
        }
        views = views.without(View::Student);
    }
    let n = env.config().common.n_robots;
    for i in 0..n {
        let pick = |buf: &mut [f32], ch: usize| -> std::ops::Range<usize> {
            if buf.is_empty() {
                0..0
            } else {
                i * ch * CELLS..(i + 1) * ch * CELLS
            }
        };
        let (r_ol, r_og, r_st) = (pick(slot.ol, 2), pick(slot.og, 3), pick(slot.st, 4));
        env.render_robot(
            i,
            views,
            &mut slot.ol[r_ol],
            &mut slot.og[r_og],
            &mut slot.st[r_st],
        );
    }
    if views.contains(View::State) {
        env.render_state(slot.state);
    }
}

/// What one env's step gets: its index, env, slots and pending-reset flag.
type StepItem<'e, 's> = (
    usize,
    (
        ((&'e mut Env, &'e mut Slot<'s>), &'e mut Slot<'s>),
        &'e mut bool,
    ),
);

impl VecEnv {
    /// Builds and resets a batch (env `i` with seed `seed + i`).
    pub fn new(cfg: BatchConfig) -> SimResult<Self> {
        Self::with_student_form(cfg, StudentForm::F32)
    }

    /// [`Self::new`], holding the student view in `form`.
    /// [`StudentForm::Bits`] is refused where it would not be exact
    /// ([`Env::student_bits_exact`]: coverage on a student grid coarser
    /// than its coverage cells).
    pub fn with_student_form(cfg: BatchConfig, form: StudentForm) -> SimResult<Self> {
        cfg.env.validate()?;
        if form == StudentForm::Bits && !Env::student_bits_exact(&cfg.env) {
            return Err(SimError::InvalidConfig {
                field: "student_form".into(),
                reason: "the student view is not exact in bits here: its grid cells are \
                         larger than the coverage cells, so the coverage map holds shares"
                    .into(),
            });
        }
        if !(1..=MAX_ENVS).contains(&cfg.num_envs) {
            return Err(SimError::InvalidConfig {
                field: "num_envs".into(),
                reason: format!("must be in 1..={MAX_ENVS}"),
            });
        }
        let m = cfg.num_envs;
        let n = cfg.env.common.n_robots;
        let state_dim = Env::state_dim(&cfg.env);
        let env_cfg = Arc::new(cfg.env.clone());
        let envs: Vec<Env> = (0..m as u64)
            .into_par_iter()
            .map(|i| Env::new(env_cfg.clone(), cfg.seed.wrapping_add(i)))
            .collect();
        let final_views = if cfg.autoreset == AutoresetMode::SameStep {
            cfg.views
        } else {
            ViewSet::NONE
        };
        let mut me = Self {
            out: Buffers::new(m, n, state_dim, cfg.views, form),
            final_obs: Buffers::new(m, n, state_dim, final_views, form),
            form,
            pending_reset: vec![false; m],
            final_info: vec![None; m],
            state_dim,
            envs,
            env_cfg,
            cfg,
        };
        me.render_all(None);
        Ok(me)
    }

    /// Resets envs. `seeds` (length M) gives each env's new seed, `None`
    /// draws it from the env's own generator; `mask` (length M) limits the
    /// reset to the envs marked `true`. Flags and rewards of reset envs are
    /// cleared.
    pub fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> SimResult<()> {
        let m = self.envs.len();
        if let Some(s) = seeds {
            if s.len() != m {
                return Err(SimError::Shape {
                    what: "seeds",
                    expected: m,
                    got: s.len(),
                });
            }
        }
        if let Some(k) = mask {
            if k.len() != m {
                return Err(SimError::Shape {
                    what: "mask",
                    expected: m,
                    got: k.len(),
                });
            }
        }
        let views = self.cfg.views;
        let mut sl = slots(&mut self.out, m);
        self.envs
            .par_iter_mut()
            .zip(sl.par_iter_mut())
            .enumerate()
            .filter(|(i, _)| mask.is_none_or(|k| k[*i]))
            .for_each(|(i, (env, slot))| {
                env.reset(seeds.map(|s| s[i]));
                render(env, views, slot);
            });
        for i in 0..m {
            if mask.is_none_or(|k| k[i]) {
                self.pending_reset[i] = false;
                self.out.reward[i] = 0.0;
                self.out.terminated[i] = false;
                self.out.truncated[i] = false;
                self.out.collisions[i] = 0;
                self.final_info[i] = None;
            }
        }
        Ok(())
    }

    /// Resets every env with seeds `seed + i`.
    pub fn reset_seeded(&mut self, seed: u64) -> SimResult<()> {
        let seeds: Vec<u64> = (0..self.envs.len() as u64)
            .map(|i| seed.wrapping_add(i))
            .collect();
        self.reset(Some(&seeds), None)
    }

    fn render_all(&mut self, mask: Option<&[bool]>) {
        let views = self.cfg.views;
        let m = self.envs.len();
        let mut sl = slots(&mut self.out, m);
        if m == 1 {
            if mask.is_none_or(|k| k[0]) {
                render(&self.envs[0], views, &mut sl[0]);
            }
            return;
        }
        self.envs
            .par_iter()
            .zip(sl.par_iter_mut())
            .enumerate()
            .filter(|(i, _)| mask.is_none_or(|k| k[*i]))
            .for_each(|(_, (env, slot))| render(env, views, slot));
    }

    /// Checks an action array without touching any env.
    pub fn check_actions(&self, actions: &[f32]) -> SimResult<()> {
        let m = self.envs.len();
        let n = self.env_cfg.common.n_robots;
        if actions.len() != m * n * 2 {
            return Err(SimError::Shape {
                what: "actions",
                expected: m * n * 2,
                got: actions.len(),
            });
        }
        if let Some(k) = actions.iter().position(|a| !a.is_finite()) {
            return Err(SimError::NonFiniteAction {
                env: k / (2 * n),
                robot: (k / 2) % n,
                component: k % 2,
                value: actions[k],
            });
        }
        if self.cfg.autoreset == AutoresetMode::Disabled {
            if let Some(i) = self.envs.iter().position(|e| e.is_done()) {
                return Err(SimError::NeedsReset(i));
            }
        }
        Ok(())
    }

    /// Steps every env with `actions` laid out `[M, N, 2]` (vx, vy in arena
    /// units per second). On error nothing has changed.
    pub fn step(&mut self, actions: &[f32]) -> SimResult<()> {
        self.check_actions(actions)?;
        let m = self.envs.len();
        let n = self.env_cfg.common.n_robots;
        let views = self.cfg.views;
        let mode = self.cfg.autoreset;
        let mut sl = slots(&mut self.out, m);
        let mut fsl = slots(&mut self.final_obs, m);
        let one = |(i, (((env, slot), fslot), pending)): StepItem<'_, '_>| {
            if *pending {
                *pending = false;
                env.reset(None);
                render(env, views, slot);
                return (0.0, false, false, 0, None);
            }
            let o = env.step(&actions[i * n * 2..(i + 1) * n * 2]);
            let done = o.terminated || o.truncated;
            let info = done.then(|| env.episode_info());
            match mode {
                AutoresetMode::SameStep if done => {
                    render(env, views, fslot);
                    env.reset(None);
                }
                AutoresetMode::NextStep if done => *pending = true,
                _ => {}
            }
            render(env, views, slot);
            (o.reward, o.terminated, o.truncated, o.collisions, info)
        };
        // One env steps on the calling thread: handing it to the pool and
        // back costs two thread wake-ups, as long as the step itself here.
        let results: Vec<(f32, bool, bool, u32, Option<EpisodeInfo>)> = if m == 1 {
            let item = (
                0,
                (
                    ((&mut self.envs[0], &mut sl[0]), &mut fsl[0]),
                    &mut self.pending_reset[0],
                ),
            );
            vec![one(item)]
        } else {
            self.envs
                .par_iter_mut()
                .zip(sl.par_iter_mut())
                .zip(fsl.par_iter_mut())
                .zip(self.pending_reset.par_iter_mut())
                .enumerate()
                .map(one)
                .collect()
        };
        for (i, (r, te, tr, c, info)) in results.into_iter().enumerate() {
            self.out.reward[i] = r;
            self.out.terminated[i] = te;
            self.out.truncated[i] = tr;
            self.out.collisions[i] = c;
            self.final_info[i] = info;
        }
        Ok(())
    }

    /// The outputs of the last reset or step.
    pub fn buffers(&self) -> &Buffers {
        &self.out
    }

    /// SameStep mode: the final observations of the envs whose episode
    /// ended in the last step (other rows hold stale data, which differs
    /// between the student forms: zeros in `f32`, the decoded empty bits
    /// in [`StudentForm::Bits`]).
    pub fn final_obs(&self) -> &Buffers {
        &self.final_obs
    }

    /// The shape of view `v` in this batch: `[M, N, C, 32, 32]` for the
    /// grids, `[M, S]` for the state.
    pub fn view_shape(&self, v: View) -> Vec<usize> {
        let m = self.num_envs();
        match v {
            View::State => vec![m, self.state_dim],
            _ => vec![m, self.n_robots(), v.channels(), GRID, GRID],
        }
    }

    /// The observation of view `v` after the last reset or step, as a
    /// zero-copy array of [`Self::view_shape`] (`None` when the view is not
    /// rendered).
    ///
    /// ```
    /// use codimad_sim::{AutoresetMode, BatchConfig, EnvConfig, TaskKind, VecEnv, View, ViewSet};
    /// let batch = VecEnv::new(BatchConfig {
    ///     env: EnvConfig::new(TaskKind::Pursuit),
    ///     num_envs: 2,
    ///     seed: 0,
    ///     views: ViewSet::student(),
    ///     autoreset: AutoresetMode::SameStep,
    /// })
    /// .unwrap();
    /// let obs = batch.obs_array(View::Student).unwrap();
    /// assert_eq!(obs.shape(), &[2, 3, 4, 32, 32]);
    /// let lidar_of_robot_1_in_env_0 = obs.slice(codimad_sim::ndarray::s![0, 1, 0, .., ..]);
    /// assert_eq!(lidar_of_robot_1_in_env_0.shape(), &[32, 32]);
    /// ```
    pub fn obs_array(&self, v: View) -> Option<ArrayViewD<'_, f32>> {
        self.array_of(&self.out, v)
    }

    /// [`Self::obs_array`] of a grid view, typed `[M, N, C, 32, 32]`
    /// (`None` for the state or a view not rendered).
    pub fn grid_array(&self, v: View) -> Option<ArrayView5<'_, f32>> {
        self.obs_array(v)?.into_dimensionality::<Ix5>().ok()
    }

    /// SameStep mode: [`Self::final_obs`] of view `v` as an array (rows of
    /// envs whose episode did not end hold stale data).
    pub fn final_obs_array(&self, v: View) -> Option<ArrayViewD<'_, f32>> {
        self.array_of(&self.final_obs, v)
    }

    fn array_of<'a>(&self, buf: &'a Buffers, v: View) -> Option<ArrayViewD<'a, f32>> {
        if !self.cfg.views.contains(v) {
            return None;
        }
        ArrayViewD::from_shape(IxDyn(&self.view_shape(v)), buf.view(v)).ok()
    }

    /// Infos of the episodes that ended in the last step, by env.
    pub fn final_info(&self) -> &[Option<EpisodeInfo>] {
        &self.final_info
    }

    /// The envs, for scripted teams and inspection.
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// The batch config.
    pub fn config(&self) -> &BatchConfig {
        &self.cfg
    }

    /// How the student view is held.
    pub fn student_form(&self) -> StudentForm {
        self.form
    }

    /// M.
    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// N.
    pub fn n_robots(&self) -> usize {
        self.env_cfg.common.n_robots
    }

    /// Length of one env's state vector.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// NextStep mode: which envs will reset on the next step.
    pub fn pending_reset(&self) -> &[bool] {
        &self.pending_reset
    }
}

mod viewset_serde {
    use super::{View, ViewSet};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &ViewSet, s: S) -> Result<S::Ok, S::Error> {
        v.iter().collect::<Vec<View>>().serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<ViewSet, D::Error> {
        Ok(ViewSet::of(&Vec::<View>::deserialize(d)?))
    }
}
