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
use codimad_policies::student::NoiseSpec;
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

use crate::agent::{cpu_text, AgentReport, PASSWORD_ENV};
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
    /// The agents' noise scale (`codimad agent --noise-scale`; 1 is the
    /// paper's sampler).
    #[arg(long, default_value_t = 1.0)]
    noise_scale: f32,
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
    /// Bearer token of the server named by --server.
    #[arg(long)]
    server_token: Option<String>,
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

/// A random 128-bit hex secret from the kernel (`/dev/urandom`).
fn secret() -> Result<String> {
    use std::io::Read;
    let mut b = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut b))
        .context("reading /dev/urandom for a password")?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

/// A new folder only this user may enter.
fn private_dir(path: &std::path::Path) -> Result<()> {
    let mut b = std::fs::DirBuilder::new();
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut b, 0o700);
    b.create(path)
        .with_context(|| format!("creating {}", path.display()))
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
        let tag = secret()?;
        let dir = std::env::temp_dir().join(format!(
            "codimad-deploy-{}-{}",
            std::process::id(),
            tag.get(..8).unwrap_or_default()
        ));
        private_dir(&dir)?;
        let users: Vec<String> = std::iter::once(OPERATOR_USER.to_string())
            .chain((0..n).map(robot_user))
            .collect();
        let passwords = users
            .into_iter()
            .map(|u| Ok((u, secret()?)))
            .collect::<Result<Vec<_>>>()?;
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

/// How long the operator waits for the embedded server's route.
const CONNECT_WAIT: Duration = Duration::from_secs(30);

/// Waits until `c` has exited or `until` has passed (it may still run).
pub fn wait_exit(c: &mut Child, until: Instant) {
    while Instant::now() < until && matches!(c.try_wait(), Ok(None)) {
        std::thread::sleep(Duration::from_millis(20));
    }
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
        let id = Some(server.service.server_id());
        let client = crate::backend::zenoh_client_on(&op, &endpoint, id, None, CONNECT_WAIT)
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
        token: Option<String>,
    ) -> Result<Self> {
        let secrets = Secrets::read(users)?;
        let net = NetConfig {
            credentials: Some(secrets.credentials(OPERATOR_USER)?),
            allow_remote,
            ..NetConfig::client(&[endpoint])
        };
        let client = crate::backend::zenoh_client_on(
            &net,
            endpoint,
            server_id,
            token,
            Duration::from_secs(10),
        )?;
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
    /// environment), running `policy` with noise seed `seed` and noise
    /// scale `noise_scale`.
    pub fn agent_command(
        &self,
        info: &RobotIoInfo,
        robot: usize,
        policy: &str,
        (seed, noise_scale): (u64, f32),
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
            .args(["--noise-scale", &noise_scale.to_string()])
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

/// The `episodes` and `status` reports of a server's robot-I/O sessions,
/// subscribed to before a session starts (so that none is missed).
pub struct Reports {
    episodes: Subscriber<FifoChannelHandler<Sample>>,
    status: Subscriber<FifoChannelHandler<Sample>>,
}

/// The JSON report in `s` if it is session `sid`'s.
fn report_of<T: serde::de::DeserializeOwned>(s: &Sample, sid: &str) -> Result<Option<T>> {
    if !s.key_expr().as_str().contains(&format!("/sessions/{sid}/")) {
        return Ok(None);
    }
    Ok(Some(serde_json::from_slice(&s.payload().to_bytes())?))
}

impl Reports {
    /// Subscribes to the reports of every robot-I/O session of `client`'s
    /// server.
    pub fn subscribe(client: &ZenohClient) -> Result<Self> {
        let any = RobotIoKeys::new(client.server_id(), "*");
        let sub = |k: String| {
            client
                .session()
                .declare_subscriber(k)
                .wait()
                .map_err(|e| anyhow::anyhow!("zenoh subscriber: {e}"))
        };
        Ok(Self {
            episodes: sub(any.episodes())?,
            status: sub(any.status())?,
        })
    }

    fn drain_episodes(
        &self,
        sid: &str,
        on: &mut impl FnMut(&EpisodeReport),
        out: &mut Vec<EpisodeReport>,
    ) -> Result<()> {
        while let Ok(Some(s)) = self.episodes.try_recv() {
            if let Some(r) = report_of::<EpisodeReport>(&s, sid)? {
                on(&r);
                out.push(r);
            }
        }
        Ok(())
    }

    /// Collects session `info`'s episode reports until it ends or fails
    /// (`on_episode` after each); the final status. Gives up at `until`, if
    /// given, and when the session is gone from the server without a final
    /// status.
    pub fn wait(
        &self,
        client: &ZenohClient,
        info: &RobotIoInfo,
        until: Option<Instant>,
        mut on_episode: impl FnMut(&EpisodeReport),
        out: &mut Vec<EpisodeReport>,
    ) -> Result<StatusReport> {
        let sid = info.session_id.as_str();
        let (mut checked, mut gone) = (Instant::now(), None::<Instant>);
        loop {
            if until.is_some_and(|u| Instant::now() > u) {
                bail!("the robot-I/O session did not end in time");
            }
            self.drain_episodes(sid, &mut on_episode, out)?;
            let got = self
                .status
                .recv_timeout(Duration::from_millis(20))
                .map_err(|e| anyhow::anyhow!("status subscriber: {e}"))?;
            if let Some(st) = got
                .map(|s| report_of::<StatusReport>(&s, sid))
                .transpose()?
                .flatten()
            {
                if matches!(st.state, RunState::Ended | RunState::Failed) {
                    // Reports published before the status are already queued.
                    self.drain_episodes(sid, &mut on_episode, out)?;
                    return Ok(st);
                }
            }
            // The server still holds the session (it closes it after the
            // final status); a session gone for 3 s has lost its status.
            if checked.elapsed() > Duration::from_secs(2) {
                checked = Instant::now();
                if client.session_info(sid).is_err() {
                    let since = *gone.get_or_insert_with(Instant::now);
                    if since.elapsed() > Duration::from_secs(3) {
                        bail!("robot-I/O session {sid} is gone from the server without a final status");
                    }
                }
            }
        }
    }
}

/// The agent processes of a deployment: any still running when this is
/// dropped are killed (a deployment that fails part-way leaves none).
pub struct Agents(pub Vec<Child>);

impl Agents {
    /// Waits for the agents (they stop at the session's end frame), killing
    /// any still running after `grace`; their reports in robot order.
    pub fn collect(mut self, grace: Duration) -> Vec<Option<AgentReport>> {
        let until = Instant::now() + grace;
        std::mem::take(&mut self.0)
            .into_iter()
            .map(|mut c| {
                wait_exit(&mut c, until);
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
}

impl Drop for Agents {
    fn drop(&mut self) {
        for c in &mut self.0 {
            if matches!(c.try_wait(), Ok(None)) {
                let _ = c.kill();
            }
            let _ = c.wait();
        }
    }
}

/// The task config a policy runs on (a student's own, with its sensing
/// radius; the task's default for `scripted`).
/// The agents check `noise_scale` too; here it fails before any starts.
fn policy_env(policy: &str, task: TaskKind, noise_scale: f32) -> Result<EnvConfig> {
    let (student, _) = crate::agent::agent_policy_noise(policy, noise_scale)?;
    let Some((kind, dir)) = student else {
        return Ok(EnvConfig::new(task));
    };
    Ok(PolicySpec::Student(kind, dir)
        .load_as(task, 0, true, NoiseSpec::default())?
        .context("no student loaded")?
        .env)
}

/// One line per agent: its compute time and CPU.
fn print_agents(agents: &[Option<AgentReport>]) {
    for (i, r) in agents.iter().enumerate() {
        match r {
            Some(r) => println!(
                "  agent {i}: {} commands, compute p50 {:.3} ms, p99 {:.3} ms, {} skipped, CPU {}",
                r.commands,
                r.compute.p50_ms,
                r.compute.p99_ms,
                r.skipped,
                cpu_text(r.cpu_share)
            ),
            None => println!("  agent {i}: no report"),
        }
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
        join_timeout_ms: a.join_timeout_s.saturating_mul(1000),
        max_steps: a.max_steps,
    })
}

/// The deployment `a` asks for: an embedded server, or a running one.
fn deployment(a: &DeployArgs, n: usize) -> Result<Deployment> {
    use crate::backend::ServerSpec;
    match (&a.server, &a.zenoh_users) {
        (None, _) => Deployment::start(n, a.port),
        (Some(ServerSpec::Zenoh { endpoint, server_id }), Some(users)) => {
            let token = a.server_token.clone();
            Deployment::connect(endpoint, server_id.as_deref(), users, a.allow_remote, token)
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
fn start_agents(a: &DeployArgs, d: &Deployment, info: &RobotIoInfo) -> Result<Agents> {
    let mut children = Agents(Vec::with_capacity(info.n_robots));
    for i in 0..info.n_robots {
        let mut c = d.agent_command(info, i, &a.policy, (a.seed as u64, a.noise_scale))?;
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
        children.0.push(child);
    }
    Ok(children)
}

/// Runs one deployment of `a` to its end.
pub fn deploy(a: &DeployArgs) -> Result<DeployOutcome> {
    let env = policy_env(&a.policy, a.task, a.noise_scale)?;
    let d = deployment(a, env.common.n_robots)?;
    let reports = Reports::subscribe(&d.client)?;
    let info = d
        .client
        .start_robot_io(&request(a, &env)?)
        .context("starting the robot-I/O session")?;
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
    let status = reports.wait(&d.client, &info, None, |_| bar.inc(1), &mut episodes);
    bar.finish_and_clear();
    let agents = children.collect(Duration::from_secs(10));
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
    crate::agent::init_logs();
    let out = deploy(&a)?;
    let infos: Vec<_> = out.episodes.iter().map(|r| r.info).collect();
    let summary = RolloutSummary::from_infos(&infos);
    if out.episodes.is_empty() {
        eprintln!("warning: no episode finished (--max-steps ended the session first): the metrics below are empty");
    }
    let mut json = crate::eval::report(a.task, &a.policy, &[summary], out.episodes.len(), a.seed);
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
    print_agents(&out.agents);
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
    crate::agent::init_logs();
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
        noise_scale: 1.0,
        join_timeout_s: 60,
        max_steps: Some(steps),
        watch: false,
        port: 0,
        json: false,
        server: None,
        zenoh_users: None,
        agents: AgentsMode::Spawn,
        allow_remote: false,
        server_token: None,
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

    println!(
        "deploy {} {}, {} robots at {} Hz for {:.0} s ({} steps, {} episodes done): observation to command p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms over {} commands; deadline misses {} ({:?} per robot); server + launcher CPU {}",
        b.task, b.policy, out.status.missed.len(), b.hz, wall, steps, out.status.episodes_done,
        l.p50_ms, l.p99_ms, l.max_ms, l.count, missed, out.status.missed, cpu_text(server_cpu)
    );
    print_agents(&out.agents);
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
