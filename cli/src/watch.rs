//! `codimad watch`: a policy stepping episodes on the embedded server, in
//! real time, with the viewer at `/` following it, until Ctrl-C.
//!
//! The policy steps the session through the service in-process (the same
//! service the HTTP server and the viewer read); the page only watches.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use codimad_client::{BatchInfo, ClientResult, EnvBatch, Observation, StepOutput};
use codimad_policies::envs::ClientEnv;
use codimad_policies::eval::Controller;
use codimad_server::http::{BackgroundOptions, BackgroundServer, ViewerOptions};
use codimad_server::{codec, CreateBatch, Limits, ResetRequest, Service};
use codimad_sim::{AutoresetMode, EnvConfig, EpisodeInfo, TaskKind, Team, TeamSpec};

/// Arguments of `codimad watch`.
#[derive(Args)]
pub struct WatchArgs {
    /// coverage, pursuit or box.
    #[arg(long)]
    task: TaskKind,
    /// KIND:PATH as in `codimad eval` (oracle, mappo-local, codimad, bc-rnn,
    /// codimad-no-rnn), or `scripted` / `random`.
    #[arg(long)]
    policy: String,
    /// Envs stepped together (the page shows one at a time).
    #[arg(long, default_value_t = 1)]
    envs: usize,
    /// Env i starts from seed `seed + i`.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Steps per second (default: real time, 1 / dt).
    #[arg(long)]
    fps: Option<f32>,
    /// Loopback port of the server and its viewer (0: any free port).
    #[arg(long, default_value_t = 0)]
    port: u16,
    /// Also list the replay files of DIR on the page.
    #[arg(long, value_name = "DIR")]
    replays: Option<PathBuf>,
    /// Require this bearer token (the printed address carries it); with a
    /// remote --server, the token sent to it.
    #[arg(long)]
    token: Option<String>,
    /// Where the episodes run: `embedded` (default: a loopback server in
    /// this process, with its viewer), or a running server,
    /// http://HOST:PORT or zenoh:tcp/HOST:PORT[?server=ID], whose own HTTP
    /// viewer then shows the session (learned policies only: the scripted
    /// and random teams read the simulation itself).
    #[arg(long, default_value = "embedded")]
    server: crate::backend::ServerSpec,
    /// Stop after this many episodes (0: run until Ctrl-C).
    #[arg(long, default_value_t = 0)]
    episodes: usize,
    /// Do not try to open a browser (xdg-open).
    #[arg(long)]
    no_open: bool,
}

/// What steps the session: a team on the service, or a policy on the
/// session as its env.
enum Stepper {
    Teams(Vec<Box<dyn Team>>),
    Policy(Box<dyn Controller>, Box<ClientEnv<ServiceBatch>>),
}

/// What chooses the commands.
enum Driver {
    /// A hand-written team per env, reading the envs' states.
    Teams(Vec<Box<dyn Team>>),
    /// A learned policy, reading the views.
    Policy(Box<dyn Controller>),
}

fn load_driver(a: &WatchArgs) -> Result<(Driver, EnvConfig)> {
    let spec: crate::policy::PolicySpec = a.policy.parse()?;
    Ok(match (&spec, spec.load(a.task, a.seed)?) {
        (crate::policy::PolicySpec::Team(kind), _) => {
            let team = TeamSpec::from(*kind);
            let teams = (0..a.envs as u64)
                .map(|i| team.team(a.seed.wrapping_add(i)))
                .collect();
            (Driver::Teams(teams), EnvConfig::new(a.task))
        }
        (_, Some(l)) => (Driver::Policy(l.controller), l.env),
        (_, None) => bail!("{} loaded no policy", a.policy),
    })
}

/// A same-step session of the service as an [`EnvBatch`], for the learned
/// policies: the outputs of each step are copied out under the lock, as
/// the in-process `LocalBatch` copies them.
struct ServiceBatch {
    svc: Service,
    info: BatchInfo,
}

impl ServiceBatch {
    /// The session `id` as the workers' env, at its observations now.
    fn open(svc: Service, id: &str) -> Result<ClientEnv<Self>> {
        let info = svc.batch_info(id)?;
        let obs = svc.inspect(id, codec::observation)?;
        Ok(ClientEnv::at_creation(Self { svc, info }, obs)?)
    }
}

impl EnvBatch for ServiceBatch {
    fn spec(&self) -> &BatchInfo {
        &self.info
    }

    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> ClientResult<Observation> {
        let req = ResetRequest {
            seeds: seeds.map(<[u64]>::to_vec),
            mask: mask.map(<[bool]>::to_vec),
        };
        Ok(self
            .svc
            .reset(&self.info.session_id, &req, |b| Ok(codec::observation(b)))?)
    }

    fn step(&mut self, actions: &[f32]) -> ClientResult<StepOutput> {
        Ok(self.svc.step(&self.info.session_id, actions, |b| {
            Ok(codec::step_output(b))
        })?)
    }
}

/// Sets the flag on the first SIGINT or SIGTERM.
fn stop_on_signals() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    std::thread::spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        else {
            return;
        };
        rt.block_on(async {
            #[cfg(unix)]
            {
                use tokio::signal::unix::{signal, SignalKind};
                match signal(SignalKind::terminate()) {
                    Ok(mut term) => {
                        tokio::select! {
                            _ = tokio::signal::ctrl_c() => {}
                            _ = term.recv() => {}
                        }
                    }
                    Err(_) => {
                        let _ = tokio::signal::ctrl_c().await;
                    }
                }
            }
            #[cfg(not(unix))]
            let _ = tokio::signal::ctrl_c().await;
        });
        f.store(true, Ordering::SeqCst);
    });
    flag
}

/// Tries `xdg-open URL` when it is on the PATH; never fails.
fn try_open(url: &str) {
    let found = std::env::var_os("PATH")
        .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join("xdg-open").is_file()));
    if !found {
        return;
    }
    match std::process::Command::new("xdg-open")
        .arg(url)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
    {
        // Reaped in the background; its exit status does not matter.
        Ok(mut child) => {
            std::thread::spawn(move || child.wait());
        }
        Err(e) => eprintln!("(could not run xdg-open: {e})"),
    }
}

/// Runs `codimad watch`.
pub fn run(a: WatchArgs) -> Result<()> {
    anyhow::ensure!((1..=64).contains(&a.envs), "--envs must be in 1..=64");
    let (mut driver, env_cfg) = load_driver(&a)?;
    let fps = a.fps.unwrap_or(1.0 / env_cfg.common.dt);
    anyhow::ensure!(fps.is_finite() && fps > 0.0, "--fps must be positive");
    if a.server != crate::backend::ServerSpec::Embedded {
        let Driver::Policy(c) = &mut driver else {
            bail!("the scripted and random teams read the simulation itself: watch them with --server embedded");
        };
        return run_remote(&a, c.as_mut(), &env_cfg, fps);
    }
    run_embedded(&a, driver, &env_cfg, fps)
}

/// Prints (and opens, unless `--no-open`) the viewer's address of session
/// `id` on the server at `base`.
fn announce_viewer(a: &WatchArgs, base: &str, id: &str) {
    let query = a
        .token
        .as_ref()
        .map(|t| format!("?token={}", percent_encode(t)))
        .unwrap_or_default();
    let url = format!("{}/{query}#/live/{id}/0", base.trim_end_matches('/'));
    println!("viewer: {url}");
    if !a.no_open {
        try_open(&url);
    }
}

/// Any policy on a session of the embedded server, with its viewer.
fn run_embedded(a: &WatchArgs, driver: Driver, env_cfg: &EnvConfig, fps: f32) -> Result<()> {
    let server = BackgroundServer::spawn_with_viewer(
        BackgroundOptions {
            limits: Limits::default(),
            token: a.token.clone(),
            ..BackgroundOptions::default()
        },
        ViewerOptions {
            port: a.port,
            replays: a.replays.clone(),
        },
    )
    .with_context(|| format!("cannot listen on 127.0.0.1:{}", a.port))?;
    let svc = server.service.clone();
    let views = match &driver {
        Driver::Teams(_) => crate::replay::grid_views(),
        Driver::Policy(c) => c.views().union(crate::replay::grid_views()),
    };
    let info = svc.create(CreateBatch {
        task: a.task.name().to_string(),
        config: serde_json::to_value(env_cfg)?,
        num_envs: a.envs,
        n_robots: None,
        seed: a.seed,
        views: views.iter().collect(),
        autoreset: AutoresetMode::SameStep,
        obs_encoding: Default::default(),
    })?;
    let id = info.session_id.clone();
    announce_viewer(a, &server.url(), &id);
    println!(
        "{} on {} env(s) of {}, {fps:.1} steps/s; Ctrl-C to stop",
        a.policy, a.envs, a.task
    );
    let stop = stop_on_signals();
    let (m, n) = (info.num_envs, info.n_robots);
    let mut stepper = match driver {
        Driver::Policy(c) => Stepper::Policy(c, Box::new(ServiceBatch::open(svc.clone(), &id)?)),
        Driver::Teams(t) => Stepper::Teams(t),
    };
    let mut reset = vec![true; m * n];
    let mut actions = vec![0.0f32; m * n * 2];
    let period = Duration::from_secs_f64(1.0 / fps as f64);
    let mut next = Instant::now();
    let mut done = 0usize;
    let seeds_now = || svc.inspect(&id, |b| b.envs().iter().map(|e| e.seed()).collect());
    let mut seeds: Vec<u64> = seeds_now()?;
    while !stop.load(Ordering::SeqCst) {
        let ended: Vec<Option<EpisodeInfo>> = match &mut stepper {
            Stepper::Teams(teams) => {
                svc.inspect(&id, |b| {
                    for ((e, t), out) in b
                        .envs()
                        .iter()
                        .zip(teams.iter_mut())
                        .zip(actions.chunks_mut(n * 2))
                    {
                        t.act(e, out);
                    }
                })?;
                svc.step(&id, &actions, |b| Ok(b.final_info().to_vec()))?
            }
            Stepper::Policy(c, env) => {
                actions = c.act(&**env, &reset)?;
                env.step(&actions)?;
                env.final_info().to_vec()
            }
        };
        let now_seeds = seeds_now()?;
        for (e, info) in ended.iter().enumerate() {
            let ended_now = info.is_some();
            reset[e * n..(e + 1) * n]
                .iter_mut()
                .for_each(|r| *r = ended_now);
            if let Some(i) = info {
                done += 1;
                print_episode(done, e, Some(seeds[e]), a.task, i);
            }
        }
        seeds = now_seeds;
        if a.episodes > 0 && done >= a.episodes {
            break;
        }
        pace(&mut next, period);
    }
    println!("stopped after {done} episodes");
    drop(server);
    Ok(())
}

/// Sleeps until `next`, then sets the step after it; a slow policy that
/// is behind does not try to catch up.
fn pace(next: &mut Instant, period: Duration) {
    *next += period;
    let now = Instant::now();
    if *next > now {
        std::thread::sleep(*next - now);
    } else {
        *next = now;
    }
}

fn print_episode(done: usize, e: usize, seed: Option<u64>, task: TaskKind, i: &EpisodeInfo) {
    let seed = seed.map(|s| format!(", seed {s}")).unwrap_or_default();
    println!(
        "episode {done} (env {e}{seed}): {} {:.1}, {}, {} collisions, {} steps, return {:.2}",
        task.metric_name(),
        i.metric,
        if i.success { "success" } else { "failure" },
        i.collisions,
        i.length,
        i.episode_return
    );
}

/// A learned policy on a session of a running server (`--server URL` or
/// zenoh), watched in that server's own viewer.
fn run_remote(a: &WatchArgs, c: &mut dyn Controller, env_cfg: &EnvConfig, fps: f32) -> Result<()> {
    let backend = crate::backend::Backend::new(&a.server, a.token.clone())?;
    let views = c.views().union(crate::replay::grid_views());
    let opened = backend.open(env_cfg, a.envs, a.seed, views)?;
    let mut env = opened.env;
    let id = opened.session_id.unwrap_or_default();
    match &a.server {
        crate::backend::ServerSpec::Http(url) => announce_viewer(a, url, &id),
        _ => println!(
            "session {id}: open the server's HTTP viewer, whose home page lists its live sessions"
        ),
    }
    println!(
        "{} on {} env(s) of {} on {}, {fps:.1} steps/s; Ctrl-C to stop",
        a.policy,
        a.envs,
        a.task,
        backend.describe()
    );
    let stop = stop_on_signals();
    let n = env.n_robots();
    let mut reset = vec![true; a.envs * n];
    let period = Duration::from_secs_f64(1.0 / fps as f64);
    let (mut next, mut done) = (Instant::now(), 0usize);
    while !stop.load(Ordering::SeqCst) && (a.episodes == 0 || done < a.episodes) {
        let actions = c.act(env.as_ref(), &reset)?;
        env.step(&actions)?;
        for (e, info) in env.final_info().iter().enumerate() {
            reset[e * n..(e + 1) * n].fill(info.is_some());
            if let Some(i) = info {
                done += 1;
                print_episode(done, e, None, a.task, i);
            }
        }
        pace(&mut next, period);
    }
    println!("stopped after {done} episodes");
    Ok(())
}

fn percent_encode(s: &str) -> String {
    s.bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn tokens_are_percent_encoded() {
        assert_eq!(super::percent_encode("a b/c~"), "a%20b%2Fc~");
    }
}
