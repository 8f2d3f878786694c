//! Robot-I/O deployments (issue 17): one `codimad agent` process per robot
//! on an embedded loopback server with zenoh access control.
//!
//! - a lockstep deployment gives exactly the episodes of `codimad eval
//!   --fused --envs 1` (every field of every episode, the return's f32 bits
//!   included) and the same commands (a digest of each robot's bits);
//! - an agent holding robot 1's credentials gets none of robot 0's
//!   observations (not even through a subscription to every key) and
//!   cannot query the server;
//! - real time: a killed agent's robot keeps its last command (counted as
//!   misses), the agent restarts and rejoins, the server goes on;
//! - lockstep: a killed agent fails the session at once with an error that
//!   names the robot (not at the deadline), the other agents stop, the
//!   server takes a new session; a silent agent fails it at the deadline.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use codimad::agent::ActionDigest;
use codimad::deploy::{wait_exit, Agents, Deployment, Reports};
use codimad_policies::envs::WorkerEnv;
use codimad_policies::eval::evaluate_controller;
use codimad_policies::eval::Controller;
use codimad_policies::student::{FusedStudent, NoiseMode, NoiseSpec};
use codimad_proto::net::{Credentials, NetConfig};
use codimad_proto::robot_io::{
    robot_user, Clock, RobotIoInfo, RobotIoKeys, RobotIoRequest, RunState, StatusReport,
};
use codimad_proto::CreateBatch;
use codimad_sim::{EpisodeInfo, TaskKind};
use zenoh::Wait;

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_codimad"))
}

/// The JSON object on the last line of a `codimad ... --json` run that
/// succeeded (`what` names it in failures).
fn last_json(out: &std::process::Output, what: &str) -> serde_json::Value {
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{what} failed: {text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(text.lines().last().expect("a JSON line")).expect("JSON")
}

fn checkpoint(task: &str, name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../checkpoints")
        .join(task)
        .join(name)
}

#[test]
fn lockstep_deployment_equals_the_fused_evaluation() {
    for (task, kind, name, scale) in [
        (TaskKind::Pursuit, "codimad", "codimad-s0", 1.0),
        (TaskKind::Pursuit, "codimad", "codimad-s0", 0.5),
        (TaskKind::BoxPushing, "bc-rnn", "bc-rnn-s0", 1.0),
        (
            TaskKind::Coverage,
            "codimad-no-rnn",
            "codimad-no-rnn-s0",
            1.0,
        ),
    ] {
        let dir = checkpoint(task.name(), name);
        let policy = format!("{kind}:{}", dir.display());
        let out = Command::new(bin())
            .args(["deploy", "--task", task.name(), "--policy", &policy])
            .args([
                "--episodes",
                "3",
                "--json",
                "--noise-scale",
                &scale.to_string(),
            ])
            .output()
            .expect("codimad deploy runs");
        let json = last_json(&out, &format!("{task} deploy"));
        let deployed: Vec<EpisodeInfo> = json["deploy"]["episodes"]
            .as_array()
            .expect("episodes")
            .iter()
            .map(|r| serde_json::from_value(r["info"].clone()).expect("an episode info"))
            .collect();
        // The same seeds as `codimad eval --seeds 1 --envs 1 --fused`, with
        // a digest of each robot's commands.
        let noise = NoiseSpec::new(NoiseMode::PerStep, scale).expect("a noise scale");
        let fused = FusedStudent::load(&dir, 0)
            .expect("student")
            .with_noise(noise);
        let env = fused.meta().env.clone();
        let mut ctrl = Digesting {
            inner: fused,
            digests: vec![ActionDigest::default(); 3],
        };
        let seed = codimad::eval::seed_base(0);
        let want =
            evaluate_controller(&mut ctrl, &env, 3, 1, seed, &mut |_| {}).expect("evaluation");
        assert_eq!(deployed, want, "{task} {kind} at noise scale {scale}");
        assert_eq!(json["deploy"]["missed"], serde_json::json!([0, 0, 0]));
        let agents = json["deploy"]["agents"].as_array().expect("agents");
        assert_eq!(agents.len(), 3);
        let steps: u64 = want.iter().map(|i| u64::from(i.length)).sum();
        for (a, d) in agents.iter().zip(&ctrl.digests) {
            assert_eq!(a["commands"].as_u64(), Some(steps), "{task}: {a}");
            // Every command, bit for bit.
            assert_eq!(
                a["actions_digest"].as_str(),
                Some(d.hex().as_str()),
                "{task}: {a}"
            );
        }
    }
}

/// A controller that digests each robot's commands as it gives them.
struct Digesting {
    inner: FusedStudent,
    digests: Vec<ActionDigest>,
}

impl Controller for Digesting {
    fn views(&self) -> codimad_sim::ViewSet {
        Controller::views(&self.inner)
    }
    fn act(
        &mut self,
        env: &WorkerEnv<'_>,
        reset: &[bool],
    ) -> codimad_policies::PolicyResult<Vec<f32>> {
        let a = Controller::act(&mut self.inner, env, reset)?;
        for (d, pair) in self.digests.iter_mut().zip(a.chunks_exact(2)) {
            d.push([pair[0], pair[1]]);
        }
        Ok(a)
    }
}

fn request(task: TaskKind, clock: Clock, episodes: u64, max_steps: Option<u64>) -> RobotIoRequest {
    RobotIoRequest {
        batch: CreateBatch {
            seed: 77,
            ..CreateBatch::new(task, 1)
        },
        clock,
        episodes,
        join_timeout_ms: 30_000,
        max_steps,
    }
}

/// A deployment of 3 robots (agents run by the test's `codimad`), its
/// reports, and a session started with `req`.
fn started(req: &RobotIoRequest) -> (Deployment, Reports, RobotIoInfo) {
    let mut d = Deployment::start(3, 0).expect("deployment");
    d.agent_exe = bin();
    let reports = Reports::subscribe(&d.client).expect("reports");
    let info = d.client.start_robot_io(req).expect("session");
    (d, reports, info)
}

fn spawn_agent(d: &Deployment, info: &RobotIoInfo, robot: usize) -> Child {
    d.agent_command(info, robot, "scripted", (0, 1.0))
        .expect("agent command")
        .stdout(Stdio::piped())
        .spawn()
        .expect("agent starts")
}

/// A zenoh session of robot `robot`'s user on the deployment.
fn robot_session(d: &Deployment, robot: usize) -> zenoh::Session {
    let user = robot_user(robot);
    let net = NetConfig {
        credentials: Some(Credentials {
            password: d.password(&user).expect("password"),
            user,
        }),
        ..NetConfig::client(&[&d.endpoint])
    };
    codimad_client::open_session(&net).expect("robot session")
}

fn wait_end(d: &Deployment, reports: &Reports, info: &RobotIoInfo, secs: u64) -> StatusReport {
    let mut eps = Vec::new();
    let until = Some(Instant::now() + Duration::from_secs(secs));
    reports
        .wait(&d.client, info, until, |_| {}, &mut eps)
        .expect("the session ends")
}

#[test]
fn an_agent_reads_only_its_own_robot() {
    let clock = Clock::RealTime { dt_ms: 50 };
    let (d, reports, info) = started(&request(TaskKind::Coverage, clock, 1, Some(40)));
    // This test is robot 1, as user robot1: it listens to robot 0's
    // observations as well as its own, and sends no command.
    let s1 = robot_session(&d, 1);
    let keys = RobotIoKeys::new(&info.server_id, &info.session_id);
    let theirs = s1
        .declare_subscriber(keys.obs(0))
        .wait()
        .expect("subscriber");
    let mine = s1
        .declare_subscriber(keys.obs(1))
        .wait()
        .expect("subscriber");
    let every = s1
        .declare_subscriber(format!("codimad/{}/**", info.server_id))
        .wait()
        .expect("subscriber");
    let token = s1
        .liveliness()
        .declare_token(keys.alive(1))
        .wait()
        .expect("token");
    let agents: Vec<Child> = [0, 2].iter().map(|&r| spawn_agent(&d, &info, r)).collect();
    let status = wait_end(&d, &reports, &info, 60);
    assert_eq!(status.state, RunState::Ended, "{status:?}");
    type Sub =
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;
    let count = |s: &Sub| std::iter::from_fn(|| s.try_recv().ok().flatten()).count();
    let (n_mine, n_theirs, n_every) = (count(&mine), count(&theirs), count(&every));
    // 40 steps and the end frame.
    assert!(n_mine >= 40, "robot 1 got {n_mine} of its own observations");
    assert_eq!(n_theirs, 0, "robot 1 read robot 0's observations");
    // A subscription to the server's whole key space gets its own frames
    // and nothing else: what reaches it is filtered key by key.
    assert_eq!(n_every, n_mine, "robot 1 read other keys");
    // Its queries are refused: no reply from the server.
    let replies = s1
        .get(format!("codimad/{}/info", info.server_id))
        .timeout(Duration::from_secs(2))
        .wait()
        .expect("get");
    assert!(replies.recv().is_err(), "robot 1 could query the server");
    // It never answered: every step missed (its command held at zero).
    assert_eq!(status.missed[1], 40, "{status:?}");
    drop(token);
    let reports = Agents(agents).collect(Duration::from_secs(10));
    assert!(
        reports.iter().all(Option::is_some),
        "the agents stopped at the end frame"
    );
    // The operator can query as before.
    assert!(d.client.info().is_ok());
}

#[test]
fn real_time_holds_a_dead_agents_command_and_takes_it_back() {
    let clock = Clock::RealTime { dt_ms: 40 };
    let (d, reports, info) = started(&request(TaskKind::Coverage, clock, 1, Some(150)));
    let mut agents: Vec<Child> = (0..3).map(|r| spawn_agent(&d, &info, r)).collect();
    std::thread::sleep(Duration::from_millis(1500));
    agents[1].kill().expect("kill robot 1's agent");
    agents[1].wait().expect("reaped");
    std::thread::sleep(Duration::from_millis(1500));
    agents[1] = spawn_agent(&d, &info, 1);
    let status = wait_end(&d, &reports, &info, 60);
    assert_eq!(status.state, RunState::Ended, "{status:?}");
    let m = &status.missed;
    // About 1.5 s at 25 Hz without robot 1 (plus its restart).
    assert!(m[1] >= 20, "robot 1 missed only {} steps: {m:?}", m[1]);
    assert!(m[1] <= 120, "robot 1 never came back: {m:?}");
    assert!(m[0] + m[2] < m[1], "{m:?}");
    let back = Agents(agents).collect(Duration::from_secs(10));
    let again = back[1].as_ref().expect("the restarted agent's report");
    assert!(again.commands >= 20, "{again:?}");
    let metrics = d
        .server
        .as_ref()
        .expect("embedded")
        .service
        .metrics()
        .render(0);
    assert!(
        metrics.contains(&format!(
            "codimad_robot_io_missed_commands_total {}",
            m.iter().sum::<u64>()
        )),
        "{metrics}"
    );
    assert!(d.client.info().is_ok(), "the server is up");
}

#[test]
fn lockstep_fails_at_once_when_an_agent_dies() {
    // A deadline far longer than the test waits: the failure must come
    // from the agent leaving, not from the deadline.
    let clock = Clock::Lockstep {
        deadline_ms: 60_000,
    };
    let (d, reports, info) = started(&request(TaskKind::Coverage, clock, 1000, None));
    let mut agents: Vec<Child> = (0..3).map(|r| spawn_agent(&d, &info, r)).collect();
    std::thread::sleep(Duration::from_millis(1000));
    agents[1].kill().expect("kill robot 1's agent");
    let t0 = Instant::now();
    let status = wait_end(&d, &reports, &info, 20);
    assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", t0.elapsed());
    assert_eq!(status.state, RunState::Failed, "{status:?}");
    let e = status.error.expect("an error");
    assert!(e.message.contains("robot 1's agent left"), "{e}");
    // The others stop at the session's end frame, without being killed.
    let until = Instant::now() + Duration::from_secs(10);
    for (i, a) in agents.iter_mut().enumerate().filter(|(i, _)| *i != 1) {
        wait_exit(a, until);
        let st = a.try_wait().expect("try_wait");
        assert!(st.is_some_and(|s| s.success()), "agent {i}: {st:?}");
    }
    Agents(agents).collect(Duration::from_secs(1));
    // The server takes a new session, and a silent agent fails it at the
    // deadline with the robot named.
    let clock = Clock::Lockstep { deadline_ms: 500 };
    let reports = Reports::subscribe(&d.client).expect("reports");
    let info = d
        .client
        .start_robot_io(&request(TaskKind::Pursuit, clock, 1, None))
        .expect("a new session");
    let s2 = robot_session(&d, 2);
    let keys = RobotIoKeys::new(&info.server_id, &info.session_id);
    let _token = s2
        .liveliness()
        .declare_token(keys.alive(2))
        .wait()
        .expect("token");
    let agents: Vec<Child> = [0, 1].iter().map(|&r| spawn_agent(&d, &info, r)).collect();
    let status = wait_end(&d, &reports, &info, 20);
    assert_eq!(status.state, RunState::Failed, "{status:?}");
    let e = status.error.expect("an error");
    assert!(
        e.message.contains("robots [2] sent no command for step 0 of episode 0 within the lockstep deadline of 500 ms"),
        "{e}"
    );
    Agents(agents).collect(Duration::from_secs(10));
}

#[test]
fn bad_requests_are_refused_with_clear_errors() {
    let d = Deployment::start(3, 0).expect("deployment");
    let mut r = request(TaskKind::Coverage, Clock::TEN_HZ, 1, None);
    r.batch.num_envs = 4;
    let e = d.client.start_robot_io(&r).unwrap_err().to_string();
    assert!(e.contains("one env"), "{e}");
    let mut r = request(TaskKind::Coverage, Clock::RealTime { dt_ms: 0 }, 1, None);
    let e = d.client.start_robot_io(&r).unwrap_err().to_string();
    assert!(e.contains("dt_ms"), "{e}");
    r.clock = Clock::TEN_HZ;
    r.max_steps = Some(0);
    let e = d.client.start_robot_io(&r).unwrap_err().to_string();
    assert!(e.contains("max_steps"), "{e}");
    r.max_steps = None;
    r.clock = Clock::TEN_HZ;
    r.join_timeout_ms = 300;
    // Nobody joins: the session fails with the robots named.
    let reports = Reports::subscribe(&d.client).expect("reports");
    let info = d.client.start_robot_io(&r).expect("session");
    let status = wait_end(&d, &reports, &info, 20);
    assert_eq!(status.state, RunState::Failed);
    let e = status.error.expect("an error");
    assert!(
        e.message
            .contains("robots [0, 1, 2] did not join within 300 ms"),
        "{e}"
    );
}

/// A noise scale other than 1 is refused for a student without diffusion
/// and for the scripted controller, by `deploy` and by `agent`, before any
/// connection; a negative scale too.
#[test]
fn a_noise_scale_needs_a_diffusion_student() {
    let bc = format!("bc-rnn:{}", checkpoint("box", "bc-rnn-s0").display());
    let codimad = format!("codimad:{}", checkpoint("pursuit", "codimad-s0").display());
    for (task, policy, scale, why) in [
        ("box", bc.as_str(), "0.5", "apply to diffusion students"),
        ("pursuit", "scripted", "0", "apply to diffusion students"),
        ("pursuit", codimad.as_str(), "-1", "finite number"),
    ] {
        let out = Command::new(bin())
            .args([
                "deploy",
                "--task",
                task,
                "--policy",
                policy,
                "--episodes",
                "1",
            ])
            .arg(format!("--noise-scale={scale}"))
            .output()
            .expect("codimad deploy runs");
        assert!(!out.status.success(), "{policy} at {scale}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(why), "{policy} at {scale}: {err}");
    }
    let out = Command::new(bin())
        .args(["agent", "--zenoh", "tcp/127.0.0.1:9", "--server-id", "x"])
        .args(["--session", "y", "--robot", "0", "--policy", &bc])
        .arg("--noise-scale=0.5")
        .output()
        .expect("codimad agent runs");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("apply to diffusion students"), "{err}");
}

/// docs/deploy/access-control.json, the file `codimad serve
/// --zenoh-access-control` takes for three robots, is what the deployment
/// itself uses (`CODIMAD_WRITE_ACCESS_CONTROL=1` rewrites it).
#[test]
fn the_shipped_access_control_file_is_the_deployments() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/deploy/access-control.json");
    let want = codimad_proto::robot_io::access_control(3);
    if std::env::var_os("CODIMAD_WRITE_ACCESS_CONTROL").is_some() {
        let text = serde_json::to_string_pretty(&want).expect("JSON") + "\n";
        std::fs::write(&path, text).expect("write the file");
    }
    let text = std::fs::read_to_string(&path).expect("the shipped file");
    let got: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    assert_eq!(got, want, "regenerate with CODIMAD_WRITE_ACCESS_CONTROL=1");
}

/// Reads `child`'s stdout lines until one starts with `prefix`.
fn line_with(out: &mut impl std::io::BufRead, prefix: &str) -> String {
    let mut line = String::new();
    loop {
        line.clear();
        let n = out.read_line(&mut line).expect("read stdout");
        assert!(n > 0, "no line starting with `{prefix}`");
        if line.starts_with(prefix) {
            return line.trim().to_string();
        }
    }
}

/// One HTTP/1.1 GET on loopback; the status line.
fn http_status(addr: &str, path: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .expect("send");
    let mut text = String::new();
    let _ = s.read_to_string(&mut text);
    text.lines().next().unwrap_or_default().to_string()
}

#[test]
fn deploy_watch_shows_the_live_session_in_the_viewer() {
    let mut child = Command::new(bin())
        .args([
            "deploy", "--task", "coverage", "--policy", "scripted", "--watch",
        ])
        .args(["--clock", "real-time", "--hz", "20", "--max-steps", "100"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("deploy starts");
    let mut out = std::io::BufReader::new(child.stdout.take().expect("stdout"));
    let url = line_with(&mut out, "viewer: ");
    // viewer: http://127.0.0.1:PORT/#/live/<id>/0
    let rest = url.trim_start_matches("viewer: http://");
    let (addr, frag) = rest.split_once('/').expect("an address");
    let id = frag.trim_start_matches("#/live/").trim_end_matches("/0");
    let status = http_status(addr, &format!("/v1/sessions/{id}/envs/0/frame"));
    assert!(status.contains("200"), "{status}");
    assert!(child.wait().expect("deploy ends").success());
}

#[test]
fn deploy_runs_on_a_served_deployment_with_its_access_control() {
    let dir = std::env::temp_dir().join(format!("codimad-deploy-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let users = dir.join("users.txt");
    let lines: Vec<String> = ["operator", "robot0", "robot1", "robot2"]
        .iter()
        .map(|u| format!("{u}:pw-of-{u}"))
        .collect();
    std::fs::write(&users, lines.join("\n")).expect("users file");
    let acl = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/deploy/access-control.json");
    let mut serve = Command::new(bin())
        .args([
            "serve",
            "--http",
            "127.0.0.1:0",
            "--zenoh",
            "tcp/127.0.0.1:0",
        ])
        .args(["--server-id", "base", "--zenoh-users"])
        .arg(&users)
        .arg("--zenoh-access-control")
        .arg(&acl)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("serve starts");
    let mut out = std::io::BufReader::new(serve.stdout.take().expect("stdout"));
    let line = line_with(&mut out, "zenoh server base on ");
    let endpoint = line.trim_start_matches("zenoh server base on ").to_string();
    let run = Command::new(bin())
        .args([
            "deploy",
            "--task",
            "pursuit",
            "--policy",
            "scripted",
            "--episodes",
            "2",
        ])
        .args([
            "--server",
            &format!("zenoh:{endpoint}?server=base"),
            "--zenoh-users",
        ])
        .arg(&users)
        .arg("--json")
        .output()
        .expect("deploy runs");
    // SIGTERM: the server shuts down cleanly (its zenoh shared memory too).
    let _ = Command::new("kill")
        .args(["-TERM", &serve.id().to_string()])
        .status();
    let until = Instant::now() + Duration::from_secs(10);
    wait_exit(&mut serve, until);
    let _ = serve.kill();
    let _ = serve.wait();
    let _ = std::fs::remove_dir_all(&dir);
    let json = last_json(&run, "deploy --server");
    assert_eq!(json["episodes"], 2, "{json}");
    assert_eq!(json["deploy"]["agents"].as_array().map(Vec::len), Some(3));
}

#[test]
fn a_server_that_stops_ends_its_agents() {
    let clock = Clock::Lockstep {
        deadline_ms: 60_000,
    };
    let (mut d, _reports, info) = started(&request(TaskKind::Coverage, clock, 1000, None));
    let mut agents: Vec<Child> = (0..3).map(|r| spawn_agent(&d, &info, r)).collect();
    std::thread::sleep(Duration::from_millis(1000));
    // The server shuts down: its driver sends every agent the end frame
    // before the zenoh session closes, and the agents exit cleanly.
    drop(d.server.take());
    let until = Instant::now() + Duration::from_secs(10);
    for (i, a) in agents.iter_mut().enumerate() {
        wait_exit(a, until);
        let st = a.try_wait().expect("try_wait");
        assert!(st.is_some_and(|s| s.success()), "agent {i}: {st:?}");
    }
    Agents(agents).collect(Duration::from_secs(1));
}
