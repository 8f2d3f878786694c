//! `codimad deploy`: a robot-I/O session and one `codimad agent` process
//! per robot, on an embedded loopback server with zenoh's access control
//! holding each agent to its own robot's keys; it runs the episodes and
//! prints the metrics as `codimad eval` does (docs/deploy.md).
//!
//! The launcher is the deployment's operator: it authenticates as user
//! `operator`, the agents as `robot<i>`, with passwords drawn for this run
//! and written to a users file only this user can read.
//!
//! # Layout
//! - [`DeployArgs`] and [`run`]: the command.
//! - [`Deployment`]: the server, the operator's session and the agents.
//! - [`DeployOutcome`]: what a finished deployment measured.

use std::io::Write as _;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use codimad_client::zenoh::ZenohClient;
use codimad_proto::net::{Credentials, NetConfig};
use codimad_proto::robot_io::{
    access_control, robot_user, Clock, EpisodeReport, RobotIoInfo, RobotIoKeys, RobotIoRequest,
    RunState, StatusReport, OPERATOR_USER,
};
use codimad_proto::CreateBatch;
use codimad_server::http::{BackgroundOptions, BackgroundServer, ViewerOptions};
use codimad_sim::{EnvConfig, RolloutSummary, TaskKind};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::Wait;

use crate::agent::{AgentReport, PASSWORD_ENV};
use crate::policy::PolicySpec;

/// How the server steps the session.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ClockKind {
    /// Every step waits for all N commands (deterministic: evaluation).
    Lockstep,
    /// Steps every 1 / --hz seconds with each robot's latest command.
    RealTime,
}

/// Who starts the agents.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum AgentsMode {
    /// `codimad deploy` starts one agent process per robot here.
    Spawn,
    /// None: the robots run their own (`codimad deploy` prints the commands).
    None,
}

/// Arguments of `codimad deploy`.
#[derive(Args, Debug)]
pub struct DeployArgs {
    /// coverage, pursuit or box.
    #[arg(long)]
    task: TaskKind,
    /// codimad:PATH, bc-rnn:PATH, codimad-no-rnn:PATH or scripted.
    #[arg(long)]
    policy: String,
    /// Episodes to run.
    #[arg(long, default_value_t = 10)]
    episodes: u64,
    /// lockstep or real-time.
    #[arg(long, value_enum, default_value = "lockstep")]
    clock: ClockKind,
    /// Control rate of the real-time clock (default: the task's 1 / dt).
    #[arg(long)]
    hz: Option<f64>,
    /// Lockstep: the longest wait for one step's commands (ms).
    #[arg(long, default_value_t = 10_000)]
    deadline_ms: u64,
    /// Evaluation seed index, as `codimad eval`'s: episode e has seed
    /// 3,000,000 + 100,000 s + e, and the agents' noise seed is s.
    #[arg(long, default_value_t = 0)]
    seed: usize,
    /// How long the server waits for the agents to join (seconds).
    #[arg(long, default_value_t = 60)]
    join_timeout_s: u64,
    /// End after this many steps in all, even mid-episode (a time-boxed
    /// run; the unfinished episode is not counted).
    #[arg(long)]
    max_steps: Option<u64>,
    /// Print the viewer's address of the live session (the server's HTTP
    /// viewer, on --port).
    #[arg(long)]
    watch: bool,
    /// Loopback port of the embedded server's HTTP side and viewer (0: any).
    #[arg(long, default_value_t = 0)]
    port: u16,
    /// Print one JSON object as the last line (eval's, with the deployment's
    /// latency, misses and agents).
    #[arg(long)]
    json: bool,
    /// A running server, `zenoh:tcp/HOST:PORT[?server=ID]`, served with
    /// --zenoh-users and --zenoh-access-control (docs/deploy.md), instead
    /// of an embedded one.
    #[arg(long, requires = "zenoh_users")]
    server: Option<crate::backend::ServerSpec>,
    /// The users file of that server: the operator's password and the
    /// agents' come from it.
    #[arg(long, value_name = "FILE")]
    zenoh_users: Option<PathBuf>,
    /// spawn (default): start the agents here; none: the robots run them.
    #[arg(long, value_enum, default_value = "spawn")]
    agents: AgentsMode,
    /// Accept a --server endpoint that is not a loopback address.
    #[arg(long)]
    allow_remote: bool,
}

/// What a finished deployment measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DeployOutcome {
    /// Every episode, in order.
    pub episodes: Vec<EpisodeReport>,
    /// The session's final status.
    pub status: StatusReport,
    /// Each agent's own report (robot order); `None` where it printed none.
    pub agents: Vec<Option<AgentReport>>,
}

/// A random 128-bit hex secret from the standard library's keyed hasher.
fn secret(salt: u64) -> String {
    use std::hash::{BuildHasher, Hasher};
    let word = |s: u64| {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u64(s);
        h.finish()
    };
    format!("{:016x}{:016x}", word(salt), word(salt ^ 0x5eed))
}

/// The users and passwords of one deployment: drawn for it (in a folder
/// removed when dropped), or read from the server's users file.
struct Secrets {
    /// The folder this run made, if it made one.
    dir: Option<PathBuf>,
    file: PathBuf,
    passwords: Vec<(String, String)>,
}

impl Secrets {
    /// `operator` and `robot0..robotN-1`, each with a fresh password.
    fn new(n: usize) -> Result<Self> {
        let dir = std::env::temp_dir().join(format!(
            "codimad-deploy-{}-{}",
            std::process::id(),
            &secret(1)[..8]
        ));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let users: Vec<String> = std::iter::once(OPERATOR_USER.to_string())
            .chain((0..n).map(robot_user))
            .collect();
        let passwords: Vec<(String, String)> = users
            .into_iter()
            .enumerate()
            .map(|(i, u)| (u, secret(100 + i as u64)))
            .collect();
        let s = Self {
            file: dir.join("users.txt"),
            dir: Some(dir),
            passwords,
        };
        let mut f = private_file(&s.users_file())?;
        for (u, p) in &s.passwords {
            writeln!(f, "{u}:{p}")?;
        }
        Ok(s)
    }

    /// The `user:password` lines of a server's users file.
    fn read(file: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(file)
            .with_context(|| format!("reading the users file {}", file.display()))?;
        let passwords = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(|l| {
                l.split_once(':')
                    .map(|(u, p)| (u.trim().to_string(), p.trim().to_string()))
                    .with_context(|| format!("{}: `{l}` is not user:password", file.display()))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            dir: None,
            file: file.to_path_buf(),
            passwords,
        })
    }

    fn users_file(&self) -> PathBuf {
        self.file.clone()
    }

    fn credentials(&self, user: &str) -> Result<Credentials> {
        let (u, p) = self
            .passwords
            .iter()
            .find(|(u, _)| u == user)
            .with_context(|| format!("no password for user {user}"))?;
        Ok(Credentials {
            user: u.clone(),
            password: p.clone(),
        })
    }
}

impl Drop for Secrets {
    fn drop(&mut self) {
        if let Some(d) = &self.dir {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// A new file only this user may read.
fn private_file(path: &std::path::Path) -> Result<std::fs::File> {
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
    o.open(path)
        .with_context(|| format!("creating {}", path.display()))
}

/// The server, the operator's session and the agents of one deployment.
pub struct Deployment {
    /// The embedded server (none when the deployment uses a running one).
    pub server: Option<BackgroundServer>,
    /// The `codimad` binary the agents run (this one by default).
    pub agent_exe: PathBuf,
    /// The server's zenoh endpoint, as the agents connect to it.
    pub endpoint: String,
    /// Whether that endpoint may be off loopback.
    pub allow_remote: bool,
    /// The operator's client of it.
    pub client: ZenohClient,
    secrets: Secrets,
}

impl Deployment {
    /// An embedded server for `n` robots with access control on, viewer on
    /// loopback `port`.
    pub fn start(n: usize, port: u16) -> Result<Self> {
        let secrets = Secrets::new(n)?;
        let net = NetConfig {
            access_control: Some(access_control(n)),
            users_file: Some(secrets.users_file()),
            ..NetConfig::peer(&["tcp/127.0.0.1:0"], &[])
        };
        let server = BackgroundServer::spawn_with_viewer(
            BackgroundOptions {
                zenoh: Some(net),
                ..BackgroundOptions::default()
            },
            ViewerOptions {
                port,
                replays: None,
            },
        )
        .context("cannot start the embedded server")?;
        let endpoint = server
            .zenoh_endpoint
            .clone()
            .context("the embedded server has no zenoh endpoint")?;
        let op = NetConfig {
            credentials: Some(secrets.credentials(OPERATOR_USER)?),
            ..NetConfig::client(&[&endpoint])
        };
        let session =
            codimad_client::open_session(&op).context("opening the operator's session")?;
        let client = ZenohClient::connect(
            session,
            server.service.server_id(),
            None,
            Duration::from_secs(30),
        )
        .context("the operator cannot reach the server")?;
        Ok(Self {
            agent_exe: std::env::current_exe().context("locating the codimad binary")?,
            server: Some(server),
            endpoint,
            allow_remote: false,
            client,
            secrets,
        })
    }

    /// A running server at `endpoint` (`server_id`, or the one there), as
    /// the operator of its users file.
    pub fn connect(
        endpoint: &str,
        server_id: Option<&str>,
        users: &std::path::Path,
        allow_remote: bool,
    ) -> Result<Self> {
        let secrets = Secrets::read(users)?;
        let net = NetConfig {
            credentials: Some(secrets.credentials(OPERATOR_USER)?),
            allow_remote,
            ..NetConfig::client(&[endpoint])
        };
        let client = crate::backend::zenoh_client_on(&net, endpoint, server_id, None)?;
        Ok(Self {
            agent_exe: std::env::current_exe().context("locating the codimad binary")?,
            server: None,
            endpoint: endpoint.to_string(),
            allow_remote,
            client,
            secrets,
        })
    }

    /// The command line of robot `robot`'s agent (its password in the
    /// environment).
    pub fn agent_command(
        &self,
        info: &RobotIoInfo,
        robot: usize,
        policy: &str,
        seed: u64,
    ) -> Result<Command> {
        let mut c = Command::new(&self.agent_exe);
        c.args(["agent", "--json", "--zenoh", &self.endpoint])
            .args([
                "--server-id",
                &info.server_id,
                "--session",
                &info.session_id,
            ])
            .args(["--robot", &robot.to_string(), "--policy", policy])
            .args(["--seed", &seed.to_string()])
            .env(
                PASSWORD_ENV,
                self.secrets.credentials(&robot_user(robot))?.password,
            );
        Ok(c)
    }

    /// The password of `user` (tests use it to connect as a robot).
    pub fn password(&self, user: &str) -> Result<String> {
        Ok(self.secrets.credentials(user)?.password)
    }
}

/// The session's `episodes` and `status` subscriptions.
pub struct Reports {
    episodes: Subscriber<FifoChannelHandler<Sample>>,
    status: Subscriber<FifoChannelHandler<Sample>>,
}

impl Reports {
    /// Subscribes to the reports of `info`'s session on `client`'s session.
    pub fn subscribe(client: &ZenohClient, info: &RobotIoInfo) -> Result<Self> {
        let keys = RobotIoKeys::new(&info.server_id, &info.session_id);
        let sub = |k: String| {
            client
                .session()
                .declare_subscriber(k)
                .wait()
                .map_err(|e| anyhow::anyhow!("zenoh subscriber: {e}"))
        };
        Ok(Self {
            episodes: sub(keys.episodes())?,
            status: sub(keys.status())?,
        })
    }

    /// Collects episode reports until the session ends or fails (`on_episode`
    /// after each); the final status. Gives up at `until`, if given.
    pub fn wait(
        &self,
        until: Option<Instant>,
        mut on_episode: impl FnMut(&EpisodeReport),
        out: &mut Vec<EpisodeReport>,
    ) -> Result<StatusReport> {
        loop {
            if until.is_some_and(|u| Instant::now() > u) {
                bail!("the robot-I/O session did not end in time");
            }
            while let Ok(Some(s)) = self.episodes.try_recv() {
                let r: EpisodeReport = serde_json::from_slice(&s.payload().to_bytes())?;
                on_episode(&r);
                out.push(r);
            }
            if let Some(s) = self
                .status
                .recv_timeout(Duration::from_millis(20))
                .map_err(|e| anyhow::anyhow!("status subscriber: {e}"))?
            {
                let st: StatusReport = serde_json::from_slice(&s.payload().to_bytes())?;
                if matches!(st.state, RunState::Ended | RunState::Failed) {
                    // Reports published before the status are already queued.
                    while let Ok(Some(s)) = self.episodes.try_recv() {
                        out.push(serde_json::from_slice(&s.payload().to_bytes())?);
                    }
                    return Ok(st);
                }
            }
        }
    }
}

/// The task config a policy runs on (a student's own, with its sensing
/// radius; the task's default for `scripted`).
fn policy_env(policy: &str, task: TaskKind) -> Result<EnvConfig> {
    if policy == "scripted" {
        return Ok(EnvConfig::new(task));
    }
    match policy.parse::<PolicySpec>()? {
        spec @ PolicySpec::Student(..) => Ok(spec
            .load_fused(task, 0)?
            .context("no student loaded")?
            .env),
        _ => bail!("deploy runs codimad:PATH, bc-rnn:PATH, codimad-no-rnn:PATH or scripted, not `{policy}`"),
    }
}

/// The robot-I/O request of `a` on `env`.
fn request(a: &DeployArgs, env: &EnvConfig) -> Result<RobotIoRequest> {
    let clock = match a.clock {
        ClockKind::Lockstep => Clock::Lockstep {
            deadline_ms: a.deadline_ms,
        },
        ClockKind::RealTime => {
            let hz = a.hz.unwrap_or(1.0 / f64::from(env.common.dt));
            anyhow::ensure!(hz.is_finite() && hz > 0.0, "--hz must be positive");
            Clock::RealTime {
                dt_ms: (1e3 / hz).round().max(1.0) as u64,
            }
        }
    };
    Ok(RobotIoRequest {
        batch: CreateBatch {
            config: serde_json::to_value(env)?,
            seed: crate::eval::seed_base(a.seed),
            ..CreateBatch::new(a.task, 1)
        },
        clock,
        episodes: a.episodes,
        join_timeout_ms: a.join_timeout_s * 1000,
        max_steps: a.max_steps,
    })
}

/// Waits for the agents (they stop at the session's end frame), killing
/// any still running after `grace`; their reports in robot order.
pub fn collect_agents(children: Vec<Child>, grace: Duration) -> Vec<Option<AgentReport>> {
    let until = Instant::now() + grace;
    children
        .into_iter()
        .map(|mut c| {
            while Instant::now() < until && matches!(c.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(20));
            }
            if matches!(c.try_wait(), Ok(None)) {
                let _ = c.kill();
            }
            let out = c.wait_with_output().ok()?;
            let text = String::from_utf8_lossy(&out.stdout);
            text.lines()
                .rev()
                .find_map(|l| serde_json::from_str(l).ok())
        })
        .collect()
}

/// The deployment `a` asks for: an embedded server, or a running one.
fn deployment(a: &DeployArgs, n: usize) -> Result<Deployment> {
    use crate::backend::ServerSpec;
    match (&a.server, &a.zenoh_users) {
        (None, _) => Deployment::start(n, a.port),
        (Some(ServerSpec::Zenoh { endpoint, server_id }), Some(users)) => {
            Deployment::connect(endpoint, server_id.as_deref(), users, a.allow_remote)
        }
        (Some(ServerSpec::Zenoh { .. }), None) => {
            bail!("--server needs --zenoh-users (the server's users file)")
        }
        (Some(other), _) => bail!(
            "robot-I/O sessions run over zenoh: --server zenoh:tcp/HOST:PORT[?server=ID], not {other:?}"
        ),
    }
}

/// Starts the agents (or, with `--agents none`, prints their commands).
fn start_agents(a: &DeployArgs, d: &Deployment, info: &RobotIoInfo) -> Result<Vec<Child>> {
    let mut children = Vec::with_capacity(info.n_robots);
    for i in 0..info.n_robots {
        let mut c = d.agent_command(info, i, &a.policy, a.seed as u64)?;
        if a.agents == AgentsMode::None {
            let args: Vec<String> = c
                .get_args()
                .map(|s| s.to_string_lossy().into_owned())
                .collect();
            println!(
                "robot {i}: {PASSWORD_ENV}=<robot{i}'s password> codimad {}",
                args.join(" ")
            );
            continue;
        }
        let child = c
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting robot {i}'s agent"))?;
        children.push(child);
    }
    Ok(children)
}

/// Runs one deployment of `a` to its end.
pub fn deploy(a: &DeployArgs) -> Result<DeployOutcome> {
    let env = policy_env(&a.policy, a.task)?;
    let d = deployment(a, env.common.n_robots)?;
    let info = d
        .client
        .start_robot_io(&request(a, &env)?)
        .context("starting the robot-I/O session")?;
    let reports = Reports::subscribe(&d.client, &info)?;
    if a.watch {
        match &d.server {
            Some(s) => println!("viewer: {}/#/live/{}/0", s.url(), info.session_id),
            None => println!(
                "viewer: the server's own HTTP viewer, at #/live/{}/0",
                info.session_id
            ),
        }
    }
    println!(
        "robot-I/O session {} on server {}",
        info.session_id, info.server_id
    );
    let children = start_agents(a, &d, &info)?;
    let bar = indicatif::ProgressBar::new(a.episodes);
    bar.set_style(indicatif::ProgressStyle::with_template(
        "{msg} [{bar:30}] {pos}/{len} episodes, eta {eta}",
    )?);
    bar.set_message(format!("deploy {} {}", a.task, a.policy));
    let mut episodes = Vec::new();
    let status = reports.wait(None, |_| bar.inc(1), &mut episodes);
    bar.finish_and_clear();
    let agents = collect_agents(children, Duration::from_secs(10));
    let status = status?;
    if status.state == RunState::Failed {
        let why = status
            .error
            .as_ref()
            .map_or("no reason given".into(), |e| e.to_string());
        bail!(
            "the robot-I/O session failed after {} episodes: {why}",
            status.episodes_done
        );
    }
    Ok(DeployOutcome {
        episodes,
        status,
        agents,
    })
}

/// Runs `codimad deploy`.
pub fn run(a: DeployArgs) -> Result<()> {
    let out = deploy(&a)?;
    let infos: Vec<_> = out.episodes.iter().map(|r| r.info).collect();
    let summary = RolloutSummary::from_infos(&infos);
    let mut json = crate::eval::report(a.task, &a.policy, &[summary], out.episodes.len());
    let l = out.status.latency;
    println!(
        "deploy: {:?} clock, {} robots; observation to command p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms over {} commands; missed commands per robot {:?}",
        a.clock,
        out.status.missed.len(),
        l.p50_ms,
        l.p99_ms,
        l.max_ms,
        l.count,
        out.status.missed
    );
    for (i, r) in out.agents.iter().enumerate() {
        match r {
            Some(r) => println!(
                "  agent {i}: compute p50 {:.3} ms, p99 {:.3} ms; CPU {}",
                r.compute.p50_ms,
                r.compute.p99_ms,
                r.cpu_share
                    .map_or("n/a".into(), |c| format!("{:.1} % of a core", 100.0 * c))
            ),
            None => println!("  agent {i}: no report"),
        }
    }
    if a.json {
        json["deploy"] = serde_json::json!({
            "clock": format!("{:?}", a.clock),
            "latency": l,
            "missed": out.status.missed,
            "episodes": out.episodes,
            "agents": out.agents,
        });
        println!("{json}");
    }
    Ok(())
}

/// Arguments of `codimad bench deploy`.
#[derive(Args, Debug)]
pub struct DeployBenchArgs {
    /// coverage, pursuit or box.
    #[arg(long, default_value = "pursuit")]
    task: TaskKind,
    /// The agents' policy.
    #[arg(long, default_value = "codimad:checkpoints/pursuit/codimad-s0")]
    policy: String,
    /// Seconds of real time to run.
    #[arg(long, default_value_t = 120.0)]
    seconds: f64,
    /// Control rate.
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
}

/// Runs `codimad bench deploy`: a real-time deployment for `seconds`.
pub fn bench(b: DeployBenchArgs) -> Result<()> {
    anyhow::ensure!(
        b.seconds.is_finite() && b.seconds > 0.0 && b.hz.is_finite() && b.hz > 0.0,
        "--seconds and --hz must be positive"
    );
    let steps = (b.seconds * b.hz).ceil() as u64;
    let a = DeployArgs {
        task: b.task,
        policy: b.policy.clone(),
        episodes: steps,
        clock: ClockKind::RealTime,
        hz: Some(b.hz),
        deadline_ms: 10_000,
        seed: 0,
        join_timeout_s: 60,
        max_steps: Some(steps),
        watch: false,
        port: 0,
        json: false,
        server: None,
        zenoh_users: None,
        agents: AgentsMode::Spawn,
        allow_remote: false,
    };
    let cpu0 = crate::agent::cpu_seconds();
    let t0 = Instant::now();
    let out = deploy(&a)?;
    let wall = t0.elapsed().as_secs_f64();
    let server_cpu = cpu0
        .zip(crate::agent::cpu_seconds())
        .map(|(c0, c1)| (c1 - c0) / wall);
    let l = out.status.latency;
    let missed: u64 = out.status.missed.iter().sum();
    let share = |c: Option<f64>| c.map_or("n/a".into(), |c| format!("{:.1} %", 100.0 * c));
    println!(
        "deploy {} {}, {} robots at {} Hz for {:.0} s ({} steps, {} episodes done): observation to command p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms over {} commands; deadline misses {} ({:?} per robot); server + launcher CPU {} of a core",
        b.task, b.policy, out.status.missed.len(), b.hz, wall, steps, out.status.episodes_done,
        l.p50_ms, l.p99_ms, l.max_ms, l.count, missed, out.status.missed, share(server_cpu)
    );
    for (i, r) in out.agents.iter().enumerate() {
        match r {
            Some(r) => println!(
                "  agent {i}: {} commands, compute p50 {:.3} ms, p99 {:.3} ms, {} skipped, CPU {} of a core",
                r.commands, r.compute.p50_ms, r.compute.p99_ms, r.skipped, share(r.cpu_share)
            ),
            None => println!("  agent {i}: no report"),
        }
    }
    if b.json {
        println!(
            "{}",
            serde_json::json!({
                "task": b.task.name(), "policy": b.policy, "hz": b.hz, "wall_s": wall,
                "steps": steps, "episodes_done": out.status.episodes_done,
                "latency": l, "missed": out.status.missed, "missed_total": missed,
                "server_cpu_share": server_cpu, "agents": out.agents,
            })
        );
    }
    Ok(())
}
