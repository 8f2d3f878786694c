//! `codimad agent`: one process for one robot of a robot-I/O session
//! (docs/deploy.md). It subscribes to its robot's observation key only,
//! runs the student on the fused inference path with that robot's own GRU
//! state, and publishes the command on its robot's command key, until the
//! session ends; then it prints its latency.
//!
//! It never hears from its teammates: the only keys it touches are
//! `robot/<i>/obs`, `robot/<i>/cmd` and its liveliness token
//! `robot/<i>/alive`, and with the deployment's access control (user
//! `robot<i>`) zenoh refuses it anything else.
//!
//! # Layout
//! - [`AgentArgs`] and [`run`]: the command.
//! - `RobotPolicy`: a student for one robot of the team, or the scripted
//!   local controller.
//! - [`AgentReport`]: what it prints at exit.

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;

use codimad_policies::student::{FusedStudent, NoiseMode, NoiseSpec, StudentKind};
use codimad_proto::net::{Credentials, NetConfig, ZenohMode};
use codimad_proto::robot_io::{robot_user, CmdFrame, Latency, ObsFrame, RobotIoKeys};
use codimad_sim::{EnvConfig, TaskKind, GRID};
use serde::{Deserialize, Serialize};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::policy::PolicySpec;

/// The environment variable an agent reads its zenoh password from (not a
/// flag: a command line is visible to every user of the host).
pub const PASSWORD_ENV: &str = "CODIMAD_ZENOH_PASSWORD";

/// Arguments of `codimad agent`.
#[derive(Args, Debug)]
pub struct AgentArgs {
    /// The zenoh endpoint to connect to (the server, or a router), e.g.
    /// `tcp/127.0.0.1:7447`.
    #[arg(long)]
    zenoh: String,
    /// The server id (`codimad/<server-id>/...`).
    #[arg(long)]
    server_id: String,
    /// The robot-I/O session id.
    #[arg(long)]
    session: String,
    /// This agent's robot, 0..N.
    #[arg(long)]
    robot: usize,
    /// codimad:PATH, bc-rnn:PATH, codimad-no-rnn:PATH (a train-student
    /// folder), or `scripted` (a reactive controller on the local view).
    #[arg(long)]
    policy: String,
    /// Seed of the diffusion noise (as `codimad eval`'s evaluation seed
    /// index: the same seed gives the same actions).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// What a diffusion student's initial DDIM noise is multiplied by (as
    /// `codimad eval --noise-scale`; 1 is the paper's sampler).
    #[arg(long, default_value_t = 1.0)]
    noise_scale: f32,
    /// zenoh user name (default `robot<i>` when a password is set in
    /// CODIMAD_ZENOH_PASSWORD); access control matches it.
    #[arg(long)]
    user: Option<String>,
    /// zenoh mode: client (default; to a router or the server) or peer.
    #[arg(long, default_value = "client")]
    mode: ZenohMode,
    /// Accept an endpoint that is not a loopback address.
    #[arg(long)]
    allow_remote: bool,
    /// Exit with an error after this long without an observation (seconds;
    /// counted from the start too, so give a robot that may boot before its
    /// base station a long one).
    #[arg(long, default_value_t = 60)]
    idle_exit_s: u64,
    /// Print the exit report as one JSON line.
    #[arg(long)]
    json: bool,
}

/// What an agent prints when it stops.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AgentReport {
    /// The robot.
    pub robot: usize,
    /// Commands sent.
    pub commands: u64,
    /// Episodes begun.
    pub episodes: u64,
    /// Observations dropped because a newer one was already waiting (real
    /// time, an agent falling behind).
    pub skipped: u64,
    /// Time from an observation's arrival to its command's publication.
    pub compute: Latency,
    /// CPU time of the process over its wall time (1.0: one core), where
    /// the kernel tells (`/proc/self/stat`).
    pub cpu_share: Option<f64>,
    /// Seconds from start to exit.
    pub wall_s: f64,
    /// Digest of every command sent, in order ([`ActionDigest`], hex): two
    /// runs that send the same commands have the same digest.
    pub actions_digest: String,
}

/// FNV-1a (64-bit) over the f32 bits of a sequence of commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActionDigest(u64);

impl Default for ActionDigest {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl ActionDigest {
    /// Takes one command.
    pub fn push(&mut self, a: [f32; 2]) {
        for b in a.iter().flat_map(|v| v.to_bits().to_le_bytes()) {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }

    /// As hex.
    pub fn hex(&self) -> String {
        format!("{:016x}", self.0)
    }
}

/// A CPU share as people read it.
pub fn cpu_text(share: Option<f64>) -> String {
    share.map_or("n/a".into(), |c| format!("{:.1} % of a core", 100.0 * c))
}

/// Logs to stderr (`RUST_LOG`, default `warn`). zenoh is held at `warn`
/// whatever `RUST_LOG` says: at `debug` it prints its whole config, the
/// user-password section included.
pub fn init_logs() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let filter = match "zenoh=warn".parse() {
        Ok(d) => filter.add_directive(d),
        Err(_) => filter,
    };
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// A policy for one robot.
enum RobotPolicy {
    Student(Box<FusedStudent>),
    Scripted { robot: usize, speed: f32 },
}

/// What an agent (and so a deployment) runs: a student folder of a kind,
/// or `None` for `scripted`; anything else is refused.
pub fn agent_policy(spec: &str) -> Result<Option<(StudentKind, PathBuf)>> {
    if spec == "scripted" {
        return Ok(None);
    }
    match spec.parse::<PolicySpec>()? {
        PolicySpec::Student(kind, dir) => Ok(Some((kind, dir))),
        _ => bail!(
            "an agent runs codimad:PATH, bc-rnn:PATH, codimad-no-rnn:PATH or scripted, not `{spec}`"
        ),
    }
}

/// [`agent_policy`] with the noise its student samples at `noise_scale`,
/// checked as `codimad eval --noise-scale` checks it.
pub fn agent_policy_noise(
    spec: &str,
    noise_scale: f32,
) -> Result<(Option<(StudentKind, PathBuf)>, NoiseSpec)> {
    let student = agent_policy(spec)?;
    let diffusion = matches!(student, Some((k, _)) if k.diffusion());
    let noise = crate::policy::student_noise(diffusion, spec, NoiseMode::PerStep, noise_scale)?;
    Ok((student, noise))
}

impl RobotPolicy {
    fn load(spec: &str, robot: usize, seed: u64, noise_scale: f32) -> Result<Self> {
        let (student, noise) = agent_policy_noise(spec, noise_scale)?;
        let Some((kind, dir)) = student else {
            let speed = EnvConfig::new(TaskKind::Coverage).common.max_speed;
            return Ok(RobotPolicy::Scripted { robot, speed });
        };
        let s = FusedStudent::load(&dir, seed)
            .with_context(|| format!("loading {}", dir.display()))?
            .with_noise(noise);
        crate::policy::check_kind(&dir, s.kind(), kind)?;
        Ok(RobotPolicy::Student(Box::new(s)))
    }

    /// The command for one observation; `reset`: a new episode.
    fn act(&mut self, f: &ObsFrame, reset: bool) -> Result<[f32; 2]> {
        match self {
            RobotPolicy::Student(s) => {
                if reset {
                    s.set_team_slot(usize::from(f.robot), usize::from(f.n_robots))?;
                }
                let a = s.act(&f.obs, &[reset])?;
                Ok([a[0], a[1]])
            }
            RobotPolicy::Scripted { robot, speed } => {
                Ok(scripted(&f.obs, *robot, usize::from(f.n_robots), *speed))
            }
        }
    }
}

/// The scripted local controller: toward the task-state mass in view
/// (channel 3), else along a heading of its own (robot i of N: angle
/// 2πi/N), pushed away from LiDAR returns and teammates (channels 0 and 2)
/// within 6 cells. It reads only its own view, like a student.
fn scripted(obs: &[f32], robot: usize, n: usize, speed: f32) -> [f32; 2] {
    let cells = GRID * GRID;
    let c = (GRID as f32 - 1.0) / 2.0;
    // Cell (row, col) relative to the robot, in cells (row 0 is the top).
    let rel = |i: usize| ((i % GRID) as f32 - c, c - (i / GRID) as f32);
    let (mut gx, mut gy, mut mass) = (0.0f32, 0.0f32, 0.0f32);
    for (i, &v) in obs
        .get(3 * cells..4 * cells)
        .unwrap_or_default()
        .iter()
        .enumerate()
    {
        let (x, y) = rel(i);
        gx += v * x;
        gy += v * y;
        mass += v;
    }
    let (mut dx, mut dy) = if mass > 1e-3 {
        let (x, y) = (gx / mass, gy / mass);
        let d = x.hypot(y).max(1e-3);
        (x / d, y / d)
    } else {
        let a = std::f32::consts::TAU * robot as f32 / n.max(1) as f32;
        (a.cos(), a.sin())
    };
    for ch in [0usize, 2] {
        for (i, &v) in obs
            .get(ch * cells..(ch + 1) * cells)
            .unwrap_or_default()
            .iter()
            .enumerate()
        {
            let (x, y) = rel(i);
            let d2 = x * x + y * y;
            if v > 0.5 && d2 > 0.25 && d2 < 36.0 {
                dx -= 4.0 * x / d2;
                dy -= 4.0 * y / d2;
            }
        }
    }
    let d = dx.hypot(dy).max(1e-3);
    [0.8 * speed * dx / d, 0.8 * speed * dy / d]
}

/// CPU seconds this process has run, all threads (user + system time of
/// `/proc/self/stat`, in Linux's fixed 100 ticks per second).
pub fn cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which may hold spaces): state is
    // field 3, utime 14, stime 15.
    let rest = s.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i)?.parse::<f64>().ok();
    Some((ticks(11)? + ticks(12)?) / 100.0)
}

fn credentials(a: &AgentArgs) -> Option<Credentials> {
    let password = std::env::var(PASSWORD_ENV).ok()?;
    Some(Credentials {
        user: a.user.clone().unwrap_or_else(|| robot_user(a.robot)),
        password,
    })
}

/// The newest observation waiting on `sub` (older ones are skipped and
/// counted), or an error after `idle` with none.
fn next_frame(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    idle: Duration,
    skipped: &mut u64,
) -> Result<ObsFrame> {
    let sample = sub
        .recv_timeout(idle)
        .map_err(|e| anyhow::anyhow!("the observation subscriber closed: {e}"))?
        .with_context(|| {
            format!(
                "no observation in {} s on `{}`: is the session running, and is this agent allowed to read its key?",
                idle.as_secs(),
                sub.key_expr()
            )
        })?;
    let mut f = ObsFrame::decode(&sample.payload().to_bytes())?;
    // Behind (real time): act on the newest, but never skip an end.
    while !f.end {
        match sub.try_recv() {
            Ok(Some(s)) => {
                f = ObsFrame::decode(&s.payload().to_bytes())?;
                *skipped += 1;
            }
            _ => break,
        }
    }
    Ok(f)
}

/// Runs `codimad agent` until its session ends.
pub fn run(a: AgentArgs) -> Result<()> {
    init_logs();
    let t_start = Instant::now();
    let cpu0 = cpu_seconds();
    let mut policy = RobotPolicy::load(&a.policy, a.robot, a.seed, a.noise_scale)?;
    let net = NetConfig {
        mode: a.mode,
        connect: vec![a.zenoh.clone()],
        allow_remote: a.allow_remote,
        credentials: credentials(&a),
        ..NetConfig::default()
    };
    let session = codimad_client::open_session(&net).context("cannot open the zenoh session")?;
    let keys = RobotIoKeys::new(&a.server_id, &a.session);
    let zerr = |what: &str, e: zenoh::Error| anyhow::anyhow!("zenoh {what}: {e}");
    let sub = session
        .declare_subscriber(keys.obs(a.robot))
        .wait()
        .map_err(|e| zerr("subscriber", e))?;
    let publisher = session
        .declare_publisher(keys.cmd(a.robot))
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(|e| zerr("publisher", e))?;
    // Declared last: the server starts stepping once every token is up, and
    // by then this agent's subscriber is in place.
    let token = session
        .liveliness()
        .declare_token(keys.alive(a.robot))
        .wait()
        .map_err(|e| zerr("liveliness token", e))?;
    let (mut compute_ms, mut episodes, mut skipped) = (Vec::new(), 0u64, 0u64);
    let mut digest = ActionDigest::default();
    let mut last_episode = None;
    let idle = Duration::from_secs(a.idle_exit_s.max(1));
    loop {
        let f = next_frame(&sub, idle, &mut skipped)?;
        if f.end {
            break;
        }
        if usize::from(f.robot) != a.robot {
            tracing::warn!(robot = f.robot, "an observation for another robot, dropped");
            continue;
        }
        let t0 = Instant::now();
        let reset = f.start || last_episode != Some(f.episode);
        episodes += u64::from(reset);
        last_episode = Some(f.episode);
        let action = policy.act(&f, reset)?;
        let cmd = CmdFrame {
            robot: f.robot,
            episode: f.episode,
            step: f.step,
            action,
        };
        publisher
            .put(cmd.encode())
            .wait()
            .map_err(|e| zerr("command put", e))?;
        compute_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        digest.push(action);
    }
    drop(token);
    let wall_s = t_start.elapsed().as_secs_f64();
    let report = AgentReport {
        robot: a.robot,
        commands: compute_ms.len() as u64,
        episodes,
        skipped,
        compute: Latency::of(&compute_ms),
        cpu_share: cpu0
            .zip(cpu_seconds())
            .map(|(c0, c1)| (c1 - c0) / wall_s.max(1e-9)),
        wall_s,
        actions_digest: digest.hex(),
    };
    let _ = session.close().wait();
    print_report(&report, a.json)
}

fn print_report(r: &AgentReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(r)?);
    } else {
        println!(
            "agent robot {}: {} commands over {} episodes; observation to command p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms; {} skipped; CPU {}",
            r.robot,
            r.commands,
            r.episodes,
            r.compute.p50_ms,
            r.compute.p99_ms,
            r.compute.max_ms,
            r.skipped,
            cpu_text(r.cpu_share)
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scripted_controller_heads_for_the_task_and_away_from_walls() {
        let cells = GRID * GRID;
        let mut obs = vec![0.0f32; 4 * cells];
        // Task state in the top-right corner: up and right.
        obs[3 * cells + 2 * GRID + 29] = 1.0;
        let a = scripted(&obs, 0, 3, 50.0);
        assert!(a[0] > 0.0 && a[1] > 0.0, "{a:?}");
        assert!((a[0].hypot(a[1]) - 40.0).abs() < 1e-3);
        // Nothing in view: its own heading (robot 0 of 3: +x).
        let b = scripted(&vec![0.0; 4 * cells], 0, 3, 50.0);
        assert!(b[0] > 39.0 && b[1].abs() < 1e-3, "{b:?}");
        // A wall just right of the robot pushes it left.
        let mut wall = vec![0.0f32; 4 * cells];
        for r in 0..GRID {
            wall[r * GRID + 18] = 1.0;
        }
        let w = scripted(&wall, 0, 3, 50.0);
        assert!(w[0] < 0.0, "{w:?}");
    }
}
