//! Task configuration: every number the paper leaves open, with its default.
//!
//! The defaults are the values documented (with reasons) in `docs/tasks.md`;
//! nothing else in the crate hard-codes a task parameter. Configs are serde
//! structs with `deny_unknown_fields`, so a misspelt override is an error,
//! not a silent no-op.

use serde::{Deserialize, Serialize};

use crate::error::{SimError, SimResult};

/// Largest team the observation and contact bookkeeping support.
pub const MAX_ROBOTS: usize = 8;
/// Largest number of obstacles per episode.
pub const MAX_OBSTACLES: usize = 16;

/// Which of the three cooperative tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    /// Cooperative coverage of the free space.
    Coverage,
    /// Pursuit of one faster, potential-field-driven evader.
    #[serde(alias = "pursuit_evasion")]
    Pursuit,
    /// Pushing a heavy box into a goal zone.
    #[serde(rename = "box", alias = "box_pushing")]
    BoxPushing,
}

impl TaskKind {
    /// All tasks, in the paper's order.
    pub const ALL: [TaskKind; 3] = [TaskKind::Coverage, TaskKind::Pursuit, TaskKind::BoxPushing];

    /// The short name used on the command line and the wire.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Coverage => "coverage",
            TaskKind::Pursuit => "pursuit",
            TaskKind::BoxPushing => "box",
        }
    }

    /// The name of the task's metric.
    pub fn metric_name(self) -> &'static str {
        match self {
            TaskKind::Coverage => "coverage_rate",
            TaskKind::Pursuit => "capture_rate",
            TaskKind::BoxPushing => "success_rate",
        }
    }
}

impl std::str::FromStr for TaskKind {
    type Err = SimError;
    fn from_str(s: &str) -> SimResult<Self> {
        match s {
            "coverage" => Ok(TaskKind::Coverage),
            "pursuit" | "pursuit_evasion" | "pursuit-evasion" => Ok(TaskKind::Pursuit),
            "box" | "box_pushing" | "box-pushing" => Ok(TaskKind::BoxPushing),
            other => Err(SimError::UnknownTask(other.to_string())),
        }
    }
}

impl std::fmt::Display for TaskKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Parameters shared by all tasks: arena, robots, obstacles, sensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CommonConfig {
    /// Side of the square arena (paper: 200).
    pub arena_size: f32,
    /// Team size N (paper: 3; 1..=8 supported).
    pub n_robots: usize,
    /// Steps per episode before truncation (paper: 200).
    pub horizon: u32,
    /// Seconds per environment step.
    pub dt: f32,
    /// Physics sub-steps per environment step.
    pub substeps: u32,
    /// Robot disc radius.
    pub robot_radius: f32,
    /// Robot mass.
    pub robot_mass: f32,
    /// Maximum robot speed (arena units per second); commands are clipped to it.
    pub max_speed: f32,
    /// Fewest obstacles per episode.
    pub obstacles_min: usize,
    /// Most obstacles per episode.
    pub obstacles_max: usize,
    /// Smallest half-extent of a rectangular obstacle.
    pub obstacle_half_min: f32,
    /// Largest half-extent of a rectangular obstacle.
    pub obstacle_half_max: f32,
    /// Free gap kept between obstacles, walls and spawned entities.
    pub spawn_clearance: f32,
    /// LiDAR range r_l; also the half-width of the oracle's egocentric window.
    pub lidar_range: f32,
    /// Sensing radius for teammates and task state in the student view. The
    /// student's window spans `±max(lidar_range, sensing_radius)`
    /// ([`CommonConfig::student_half_width`]); the oracle's inputs do not
    /// depend on it.
    pub sensing_radius: f32,
    /// Penalty per collision start (robot-robot or robot-obstacle/wall).
    pub collision_penalty: f32,
    /// Distance under which two bodies count as touching.
    pub contact_tolerance: f32,
    /// Shaping penalty per step for coming close to what a collision
    /// counts (a teammate, a wall, an obstacle): each such pair within
    /// `proximity_margin` of each other, surface to surface, costs
    /// `proximity_penalty * (1 - gap / proximity_margin)` (docs/tasks.md,
    /// "Proximity shaping"). 0 (the default) turns it off.
    pub proximity_penalty: f32,
    /// Gap (surface to surface) under which the proximity penalty applies;
    /// the default, 5, is one step at the speed limit (`max_speed * dt`).
    pub proximity_margin: f32,
}

impl CommonConfig {
    /// Half-width of the student's egocentric window:
    /// `max(lidar_range, sensing_radius)`. The LiDAR channel inside it still
    /// ends at `lidar_range`; teammates and task state at `sensing_radius`.
    pub fn student_half_width(&self) -> f32 {
        self.lidar_range.max(self.sensing_radius)
    }
}

impl Default for CommonConfig {
    fn default() -> Self {
        Self {
            arena_size: 200.0,
            n_robots: 3,
            horizon: 200,
            dt: 0.1,
            substeps: 1,
            robot_radius: 3.0,
            robot_mass: 1.0,
            max_speed: 50.0,
            obstacles_min: 4,
            obstacles_max: 7,
            obstacle_half_min: 5.0,
            obstacle_half_max: 12.0,
            spawn_clearance: 8.0,
            lidar_range: 48.0,
            sensing_radius: 48.0,
            collision_penalty: 1.0,
            contact_tolerance: 0.25,
            proximity_penalty: 0.0,
            proximity_margin: 5.0,
        }
    }
}

/// Coverage task parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoverageConfig {
    /// Side of one coverage-grid cell.
    pub cell_size: f32,
    /// A cell is covered once a robot centre comes within r_c of its centre.
    pub coverage_radius: f32,
    /// Reward per newly covered cell.
    pub reward_per_cell: f32,
    /// Coverage fraction that completes the task (terminates with the bonus).
    pub completion_fraction: f32,
    /// Bonus when the completion fraction is reached.
    pub completion_bonus: f32,
    /// Coverage fraction at episode end that counts as a success.
    pub success_fraction: f32,
}

impl Default for CoverageConfig {
    fn default() -> Self {
        Self {
            cell_size: 5.0,
            coverage_radius: 12.0,
            reward_per_cell: 0.05,
            completion_fraction: 0.99,
            completion_bonus: 10.0,
            success_fraction: 0.90,
        }
    }
}

/// Pursuit-evasion task parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PursuitConfig {
    /// Evader disc radius.
    pub evader_radius: f32,
    /// Evader max speed as a multiple of the pursuers' (paper: 2).
    pub evader_speed_ratio: f32,
    /// Capture radius r_e (pursuer centre to evader centre).
    pub capture_radius: f32,
    /// Range within which the evader feels a pursuer.
    pub evader_sense_range: f32,
    /// Repulsion gain of a pursuer.
    pub pursuer_gain: f32,
    /// Range within which the evader feels a wall or obstacle.
    pub wall_range: f32,
    /// Repulsion gain of walls and obstacles.
    pub wall_gain: f32,
    /// Tangential (sliding) share of the wall and obstacle field.
    pub swirl: f32,
    /// Field magnitude at which the evader reaches full speed.
    pub field_saturation: f32,
    /// Least distance between the evader and any pursuer at spawn.
    pub spawn_distance: f32,
    /// Reward on capture.
    pub capture_bonus: f32,
    /// Reward per unit decrease of the mean pursuer-evader distance.
    pub shaping_coef: f32,
}

impl Default for PursuitConfig {
    fn default() -> Self {
        Self {
            evader_radius: 3.0,
            evader_speed_ratio: 2.0,
            capture_radius: 7.0,
            evader_sense_range: 80.0,
            pursuer_gain: 1.0,
            wall_range: 15.0,
            wall_gain: 1.0,
            swirl: 1.0,
            field_saturation: 0.004,
            spawn_distance: 40.0,
            capture_bonus: 10.0,
            shaping_coef: 0.05,
        }
    }
}

/// How a robot touching the box pushes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PushNormal {
    /// Along the line from the robot to the box centre (a robot behind the
    /// box pushes it away from itself in any direction).
    Centre,
    /// Along the normal of the nearest face (axis-aligned, or diagonal at a
    /// corner): the box only moves along x or y unless pushed at a corner.
    Face,
    /// Toward the box centre (as `centre`), with the strength of the
    /// command's component along the nearest face's normal (as `face`): the
    /// strongest push is straight into the face, which does not slide the
    /// robot along it into a teammate.
    CentreFace,
}

/// Box-pushing task parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoxConfig {
    /// Half side of the square box.
    pub box_half: f32,
    /// Static (Coulomb) ground friction of the box, in multiples of one robot's
    /// full-speed push: the summed push must exceed it to move the box.
    pub friction_ratio: f32,
    /// Box speed per unit of push above the friction threshold.
    pub box_mobility: f32,
    /// Radius of the goal zone; success when the box centre enters it.
    pub goal_radius: f32,
    /// Least initial box-to-goal distance.
    pub goal_distance_min: f32,
    /// Largest initial box-to-goal distance.
    pub goal_distance_max: f32,
    /// Least distance of the box centre from the walls at spawn.
    pub box_wall_margin: f32,
    /// Reward per unit of box progress toward the goal.
    pub progress_coef: f32,
    /// Reward per step in which two or more robots touch the box.
    pub contact_bonus: f32,
    /// Reward per unit decrease of the mean robot-to-box gap (approach shaping).
    pub approach_coef: f32,
    /// Reward per unit decrease of the mean robot distance to the push point
    /// behind the box (the side away from the goal): potential-based shaping.
    pub slot_coef: f32,
    /// Reward per step per unit of the robots' summed push toward the goal
    /// (in full-speed pushes), whether or not it beats the friction.
    pub press_coef: f32,
    /// Direction in which a touching robot pushes the box.
    pub push_normal: PushNormal,
    /// Reward on success.
    pub success_bonus: f32,
}

impl Default for BoxConfig {
    fn default() -> Self {
        Self {
            box_half: 12.0,
            friction_ratio: 0.9,
            box_mobility: 0.8,
            goal_radius: 15.0,
            goal_distance_min: 50.0,
            goal_distance_max: 100.0,
            box_wall_margin: 30.0,
            progress_coef: 1.0,
            contact_bonus: 0.05,
            approach_coef: 0.0,
            slot_coef: 1.0,
            press_coef: 0.2,
            push_normal: PushNormal::Centre,
            success_bonus: 10.0,
        }
    }
}

/// The task-specific part of an [`EnvConfig`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TaskParams {
    /// Coverage parameters.
    Coverage(CoverageConfig),
    /// Pursuit-evasion parameters.
    Pursuit(PursuitConfig),
    /// Box-pushing parameters.
    #[serde(rename = "box")]
    BoxPushing(BoxConfig),
}

/// Full configuration of one environment (all envs of a batch share it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// Arena, robots and sensors.
    #[serde(default)]
    pub common: CommonConfig,
    /// The task and its parameters.
    pub task: TaskParams,
}

impl EnvConfig {
    /// The documented defaults for a task.
    pub fn new(kind: TaskKind) -> Self {
        let task = match kind {
            TaskKind::Coverage => TaskParams::Coverage(CoverageConfig::default()),
            TaskKind::Pursuit => TaskParams::Pursuit(PursuitConfig::default()),
            TaskKind::BoxPushing => TaskParams::BoxPushing(BoxConfig::default()),
        };
        let mut common = CommonConfig::default();
        if kind == TaskKind::BoxPushing {
            // Pushers side by side touch easily; at 1.0 the box oracle
            // collided 5-9 times per episode and almost no episode passed
            // the recorder's collision-free filter (docs/tasks.md).
            common.collision_penalty = 3.0;
        }
        if kind != TaskKind::Coverage {
            // The student sees teammates, the evader, the box and the goal
            // within 96 units, on a ±96 window (6 units per cell): at 48 the
            // evader was in view in 16 % of the recorded rows, at 96 in 75 %
            // (docs/tasks.md, "The student's view"). Coverage keeps 48: its
            // 5-unit cells would alias on a 6-unit grid.
            common.sensing_radius = 96.0;
        }
        Self { common, task }
    }

    /// Which task this config describes.
    pub fn kind(&self) -> TaskKind {
        match self.task {
            TaskParams::Coverage(_) => TaskKind::Coverage,
            TaskParams::Pursuit(_) => TaskKind::Pursuit,
            TaskParams::BoxPushing(_) => TaskKind::BoxPushing,
        }
    }

    /// The defaults of `kind` with a JSON object merged on top, e.g.
    /// `{"common": {"n_robots": 4}, "task": {"capture_radius": 8}}`.
    /// Unknown keys and wrong types are errors; the result is validated.
    pub fn with_overrides(kind: TaskKind, overrides: &serde_json::Value) -> SimResult<Self> {
        Self::new(kind).merged(overrides)
    }

    /// This config with a JSON object merged on top (as
    /// [`EnvConfig::with_overrides`] does on the defaults): a resumed run
    /// goes on with its checkpoint's config and only what it overrides.
    /// Unknown keys, wrong types and a changed task kind are errors; the
    /// result is validated.
    pub fn merged(&self, overrides: &serde_json::Value) -> SimResult<Self> {
        let kind = self.kind();
        let mut base =
            serde_json::to_value(self).map_err(|e| SimError::ConfigParse(e.to_string()))?;
        if !overrides.is_null() {
            if !overrides.is_object() {
                return Err(SimError::ConfigParse(
                    "overrides must be a JSON object".into(),
                ));
            }
            merge(&mut base, overrides);
        }
        let cfg: Self =
            serde_json::from_value(base).map_err(|e| SimError::ConfigParse(e.to_string()))?;
        if cfg.kind() != kind {
            return Err(SimError::ConfigParse(format!(
                "override changes the task kind to `{}`; create a batch of that task instead",
                cfg.kind()
            )));
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every field; the error names the first one out of range.
    pub fn validate(&self) -> SimResult<()> {
        let c = &self.common;
        validate_common(c)?;
        match &self.task {
            TaskParams::Coverage(t) => validate_coverage(c, t),
            TaskParams::Pursuit(t) => validate_pursuit(c, t),
            TaskParams::BoxPushing(t) => validate_box(c, t),
        }
    }
}

/// An `invalid_config` error for `field`.
fn bad(field: &str, reason: &str) -> SimResult<()> {
    Err(SimError::InvalidConfig {
        field: field.to_string(),
        reason: reason.to_string(),
    })
}

fn pos(v: f32) -> bool {
    v.is_finite() && v > 0.0
}

fn nonneg(v: f32) -> bool {
    v.is_finite() && v >= 0.0
}

fn validate_common(c: &CommonConfig) -> SimResult<()> {
    if !(c.arena_size.is_finite() && (50.0..=2000.0).contains(&c.arena_size)) {
        return bad("common.arena_size", "must be in [50, 2000]");
    }
    if !(1..=MAX_ROBOTS).contains(&c.n_robots) {
        return bad("common.n_robots", "must be in 1..=8");
    }
    if !(1..=100_000).contains(&c.horizon) {
        return bad("common.horizon", "must be in 1..=100000");
    }
    if !(pos(c.dt) && c.dt <= 1.0) {
        return bad("common.dt", "must be in (0, 1]");
    }
    if !(1..=16).contains(&c.substeps) {
        return bad("common.substeps", "must be in 1..=16");
    }
    if !(pos(c.robot_radius) && c.robot_radius < c.arena_size / 20.0) {
        return bad(
            "common.robot_radius",
            "must be positive and below arena_size / 20",
        );
    }
    if !pos(c.robot_mass) {
        return bad("common.robot_mass", "must be positive");
    }
    if !pos(c.max_speed) {
        return bad("common.max_speed", "must be positive");
    }
    if c.obstacles_min > c.obstacles_max || c.obstacles_max > MAX_OBSTACLES {
        return bad(
            "common.obstacles_max",
            "need obstacles_min <= obstacles_max <= 16",
        );
    }
    if !(pos(c.obstacle_half_min) && c.obstacle_half_min <= c.obstacle_half_max)
        || c.obstacle_half_max > c.arena_size / 8.0
    {
        return bad(
            "common.obstacle_half_min",
            "need 0 < obstacle_half_min <= obstacle_half_max <= arena_size / 8",
        );
    }
    if !nonneg(c.spawn_clearance) {
        return bad("common.spawn_clearance", "must be >= 0");
    }
    if !(pos(c.lidar_range) && c.lidar_range <= c.arena_size) {
        return bad("common.lidar_range", "must be in (0, arena_size]");
    }
    if !(pos(c.sensing_radius) && c.sensing_radius <= c.arena_size * 1.5) {
        return bad("common.sensing_radius", "must be in (0, 1.5 * arena_size]");
    }
    if !nonneg(c.collision_penalty) {
        return bad("common.collision_penalty", "must be >= 0");
    }
    if !nonneg(c.contact_tolerance) {
        return bad("common.contact_tolerance", "must be >= 0");
    }
    if !nonneg(c.proximity_penalty) {
        return bad("common.proximity_penalty", "must be >= 0");
    }
    if !pos(c.proximity_margin) {
        return bad("common.proximity_margin", "must be > 0");
    }
    Ok(())
}

fn validate_coverage(c: &CommonConfig, t: &CoverageConfig) -> SimResult<()> {
    if !(pos(t.cell_size) && t.cell_size <= c.arena_size / 4.0) {
        return bad("task.cell_size", "must be in (0, arena_size / 4]");
    }
    if !pos(t.coverage_radius) {
        return bad("task.coverage_radius", "must be positive");
    }
    if !(t.completion_fraction > 0.0 && t.completion_fraction <= 1.0) {
        return bad("task.completion_fraction", "must be in (0, 1]");
    }
    if !(t.success_fraction > 0.0 && t.success_fraction <= 1.0) {
        return bad("task.success_fraction", "must be in (0, 1]");
    }
    if !(t.reward_per_cell.is_finite() && t.completion_bonus.is_finite()) {
        return bad("task.reward_per_cell", "rewards must be finite");
    }
    Ok(())
}

fn validate_pursuit(c: &CommonConfig, t: &PursuitConfig) -> SimResult<()> {
    if !pos(t.evader_radius) {
        return bad("task.evader_radius", "must be positive");
    }
    if !pos(t.evader_speed_ratio) {
        return bad("task.evader_speed_ratio", "must be positive");
    }
    if !(pos(t.capture_radius) && t.capture_radius > c.robot_radius) {
        return bad("task.capture_radius", "must exceed common.robot_radius");
    }
    if !(pos(t.evader_sense_range) && pos(t.wall_range) && pos(t.field_saturation)) {
        return bad(
            "task.evader_sense_range",
            "ranges and saturation must be positive",
        );
    }
    if !(nonneg(t.pursuer_gain) && nonneg(t.wall_gain) && nonneg(t.swirl)) {
        return bad("task.pursuer_gain", "gains must be >= 0");
    }
    if !(nonneg(t.spawn_distance) && t.spawn_distance < c.arena_size / 2.0) {
        return bad("task.spawn_distance", "must be in [0, arena_size / 2)");
    }
    if !(t.capture_bonus.is_finite() && t.shaping_coef.is_finite()) {
        return bad("task.capture_bonus", "rewards must be finite");
    }
    Ok(())
}

fn validate_box(c: &CommonConfig, t: &BoxConfig) -> SimResult<()> {
    if !(pos(t.box_half) && t.box_half < c.arena_size / 8.0) {
        return bad("task.box_half", "must be in (0, arena_size / 8)");
    }
    if !nonneg(t.friction_ratio) {
        return bad("task.friction_ratio", "must be >= 0");
    }
    if !pos(t.box_mobility) {
        return bad("task.box_mobility", "must be positive");
    }
    if !pos(t.goal_radius) {
        return bad("task.goal_radius", "must be positive");
    }
    if !(nonneg(t.goal_distance_min)
        && t.goal_distance_min <= t.goal_distance_max
        && t.goal_distance_max < c.arena_size)
    {
        return bad(
            "task.goal_distance_max",
            "need 0 <= goal_distance_min <= goal_distance_max < arena_size",
        );
    }
    if !(t.box_wall_margin > t.box_half && t.box_wall_margin < c.arena_size / 2.0 - 1.0) {
        return bad(
            "task.box_wall_margin",
            "must be in (box_half, arena_size / 2 - 1)",
        );
    }
    if !(t.progress_coef.is_finite()
        && t.contact_bonus.is_finite()
        && t.approach_coef.is_finite()
        && t.slot_coef.is_finite()
        && t.press_coef.is_finite()
        && t.success_bonus.is_finite())
    {
        return bad("task.progress_coef", "rewards must be finite");
    }
    Ok(())
}

/// RFC 7386-style merge of `patch` into `base` (objects merge, the rest replaces).
fn merge(base: &mut serde_json::Value, patch: &serde_json::Value) {
    match (base, patch) {
        (serde_json::Value::Object(b), serde_json::Value::Object(p)) => {
            for (k, v) in p {
                match b.get_mut(k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        (b, p) => *b = p.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_for_every_task() {
        for k in TaskKind::ALL {
            EnvConfig::new(k).validate().unwrap();
            assert_eq!(EnvConfig::new(k).kind(), k);
        }
    }

    #[test]
    fn overrides_merge_and_unknown_keys_fail() {
        let cfg = EnvConfig::with_overrides(
            TaskKind::Pursuit,
            &serde_json::json!({"common": {"n_robots": 5}, "task": {"capture_radius": 7.5}}),
        )
        .unwrap();
        assert_eq!(cfg.common.n_robots, 5);
        match cfg.task {
            TaskParams::Pursuit(p) => assert_eq!(p.capture_radius, 7.5),
            _ => panic!("wrong task"),
        }
        let err = EnvConfig::with_overrides(
            TaskKind::Coverage,
            &serde_json::json!({"common": {"n_robtos": 5}}),
        )
        .unwrap_err();
        assert!(
            matches!(err, SimError::ConfigParse(ref m) if m.contains("n_robtos")),
            "{err}"
        );
    }

    #[test]
    fn invalid_values_name_the_field() {
        for (patch, field) in [
            (
                serde_json::json!({"common": {"n_robots": 0}}),
                "common.n_robots",
            ),
            (
                serde_json::json!({"common": {"n_robots": 9}}),
                "common.n_robots",
            ),
            (serde_json::json!({"common": {"dt": -1.0}}), "common.dt"),
            (
                serde_json::json!({"task": {"cell_size": 0.0}}),
                "task.cell_size",
            ),
        ] {
            match EnvConfig::with_overrides(TaskKind::Coverage, &patch) {
                Err(SimError::InvalidConfig { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{patch}: expected InvalidConfig, got {other:?}"),
            }
        }
    }

    #[test]
    fn task_names_parse() {
        assert_eq!("box".parse::<TaskKind>().unwrap(), TaskKind::BoxPushing);
        assert_eq!(
            "pursuit-evasion".parse::<TaskKind>().unwrap(),
            TaskKind::Pursuit
        );
        assert!("soccer".parse::<TaskKind>().is_err());
    }
}
