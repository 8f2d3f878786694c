//! `codimad bench transport`: steps/s and round-trip latency of every
//! back end of `EnvBatch` (in-process, HTTP-JSON, HTTP-binary, zenoh, each
//! binary one also with the `packed` observation encoding) on a server
//! embedded in this process (loopback, its own runtime), so client and
//! server share the machine's cores as on one host. With `--link
//! RATE[,DELAY]` the network transports go through a shaping proxy on
//! loopback ([`crate::link`]), as across a real link. The `*-inflight`
//! rows split the M envs into `--in-flight` K sessions of M / K, stepped
//! with their requests in flight together ([`codimad_client::InFlight`]).

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use clap::ValueEnum;
use codimad_client::{
    EnvBatch, Format, HttpClient, InFlight, LocalBatch, ObsEncoding, SendBatch, ZenohClient,
};
use codimad_server::http::{BackgroundOptions, BackgroundServer};
use codimad_server::zenoh::NetConfig;
use codimad_server::CreateBatch;
use codimad_sim::TaskKind;

use crate::link::{LinkSpec, ShapedLink};

/// Arguments of `codimad bench transport`.
#[derive(Args)]
pub struct TransportBenchArgs {
    /// M, envs per batch; both 1 and 64 when not given.
    #[arg(long)]
    envs: Option<usize>,
    /// coverage, pursuit or box.
    #[arg(long, default_value = "coverage")]
    task: TaskKind,
    /// Timed steps per transport (default: 3000 at M = 1, 300 at M >= 64,
    /// in between scaled; JSON gets a quarter).
    #[arg(long)]
    steps: Option<usize>,
    /// Only these transports (comma separated; default: all).
    #[arg(long, value_delimiter = ',')]
    only: Vec<Transport>,
    /// Run the network transports through a shaping proxy on 127.0.0.1:
    /// RATE[,DELAY], e.g. `1gbit,0.25ms` or `100mbit,1ms` (rate each way,
    /// added one-way delay).
    #[arg(long, value_name = "RATE[,DELAY]")]
    link: Option<LinkSpec>,
    /// The timed steps of each transport are split over this many rounds,
    /// every transport taking its turn in each (so that a slow spell of a
    /// shared machine does not fall on one transport only).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    rounds: u32,
    /// How long the `in-process-idle` row sleeps before each timed step, in
    /// µs (about the bare round trip of a packed 64-env answer over a
    /// 1 Gbit/s, 0.25 ms link: the time a server idles between two steps).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    idle_us: u64,
    /// K of the `*-inflight` rows: the M envs are K sessions of M / K
    /// (M must be a multiple of K), each with one step request in flight
    /// while the others' answers are read. Those rows are left out at an M
    /// that K does not divide (M = 1 for K > 1).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=64))]
    in_flight: u32,
    /// Print each row's CPU per env-step by thread (rayon's pool `codimad`,
    /// the clients' `main`, the in-flight workers `inflight`, the shaping
    /// proxy's `link-*`, zenoh's and the HTTP server's threads): where the
    /// time goes.
    #[arg(long)]
    threads: bool,
    /// Print one JSON object `{"results": [...]}` as the last line.
    #[arg(long)]
    json: bool,
}

/// What one row steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Transport {
    /// `LocalBatch`: no transport at all.
    InProcess,
    /// `LocalBatch` stepped after an idle gap (`--idle-us`, not timed): the
    /// step as a server runs it when each request comes after a round trip.
    InProcessIdle,
    /// HTTP with JSON bodies.
    HttpJson,
    /// HTTP with safetensors bodies, `f32` views.
    HttpBinary,
    /// HTTP with safetensors bodies, `packed` views.
    HttpPacked,
    /// zenoh with safetensors bodies (shared memory for large answers).
    Zenoh,
    /// zenoh with safetensors bodies, `packed` views.
    ZenohPacked,
    /// zenoh with JSON bodies.
    ZenohJson,
    /// HTTP, `packed` views, K sessions of M / K in flight together.
    HttpPackedInflight,
    /// zenoh, `packed` views, K sessions of M / K in flight together.
    ZenohPackedInflight,
    /// A bare TCP round trip of the `f32` step answer's size: the floor of
    /// any TCP transport.
    TcpFloor,
    /// The same with the `packed` step answer's size.
    TcpFloorPacked,
}

impl Transport {
    fn name(self) -> &'static str {
        match self {
            Transport::InProcess => "in-process",
            Transport::InProcessIdle => "in-process-idle",
            Transport::HttpJson => "http-json",
            Transport::HttpBinary => "http-binary",
            Transport::HttpPacked => "http-packed",
            Transport::Zenoh => "zenoh",
            Transport::ZenohPacked => "zenoh-packed",
            Transport::ZenohJson => "zenoh-json",
            Transport::HttpPackedInflight => "http-packed-inflight",
            Transport::ZenohPackedInflight => "zenoh-packed-inflight",
            Transport::TcpFloor => "tcp-floor",
            Transport::TcpFloorPacked => "tcp-floor-packed",
        }
    }

    fn is_json(self) -> bool {
        matches!(self, Transport::HttpJson | Transport::ZenohJson)
    }

    fn is_inflight(self) -> bool {
        matches!(
            self,
            Transport::HttpPackedInflight | Transport::ZenohPackedInflight
        )
    }
}

/// The floor of any TCP transport: a 64-byte request out and an answer of
/// the step's size back over a plain loopback socket (no HTTP, no codec, a
/// buffer kept between steps), answered by a thread of this process.
struct TcpFloor {
    stream: TcpStream,
    answer: Vec<u8>,
    _link: Option<ShapedLink>,
}

impl TcpFloor {
    /// A floor answering `bytes`, through a shaped `link` when given.
    fn start(bytes: usize, link: Option<LinkSpec>) -> Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0").context("tcp-floor: bind")?;
        let addr = listener.local_addr()?;
        std::thread::Builder::new().name("tcp-floor".into()).spawn(
            move || -> std::io::Result<()> {
                let (mut s, _) = listener.accept()?;
                s.set_nodelay(true)?;
                let data = vec![7u8; bytes];
                let mut request = [0u8; 64];
                // Ends when the client's socket closes.
                while s.read_exact(&mut request).is_ok() {
                    s.write_all(&data)?;
                }
                Ok(())
            },
        )?;
        let link = link.map(|l| ShapedLink::start(addr, l)).transpose()?;
        let to = link.as_ref().map_or(addr, ShapedLink::addr);
        let stream = TcpStream::connect(to).context("tcp-floor: connect")?;
        stream.set_nodelay(true)?;
        Ok(Self {
            stream,
            answer: vec![0u8; bytes],
            _link: link,
        })
    }

    fn round_trip(&mut self) -> Result<()> {
        self.stream.write_all(&[1u8; 64])?;
        self.stream.read_exact(&mut self.answer)?;
        Ok(())
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// What a run steps: a batch through one back end, K batches in flight,
/// or the TCP floor.
enum Stepper {
    Batch(Box<dyn EnvBatch>, Vec<f32>),
    InFlight(Pipeline),
    Floor(TcpFloor),
}

/// K batches in flight: each batch's actions, the batch whose answer comes
/// next, and how many requests the current turn still sends.
struct Pipeline {
    pool: InFlight,
    actions: Vec<Vec<f32>>,
    next: usize,
    to_send: usize,
}

impl Pipeline {
    /// Primes up to K batches for a turn of `n` answers; the turn sends
    /// exactly `n` requests, so its `n` answers leave nothing in flight
    /// (the next turn, or another row's, is not charged for them).
    fn begin(&mut self, n: usize) -> Result<()> {
        let k = self.pool.len();
        self.to_send = n;
        for j in 0..k.min(n) {
            self.send((self.next + j) % k)?;
        }
        Ok(())
    }

    fn send(&mut self, k: usize) -> Result<()> {
        let a = self.actions.get(k).cloned().unwrap_or_default();
        self.pool.send(k, a)?;
        self.to_send = self.to_send.saturating_sub(1);
        Ok(())
    }

    /// The next batch's answer, and its next request while the turn has any.
    fn step(&mut self) -> Result<()> {
        let k = self.next;
        self.pool.recv(k).context("in-flight step")?;
        if self.to_send > 0 {
            self.send(k)?;
        }
        self.next = (k + 1) % self.pool.len();
        Ok(())
    }
}

impl Stepper {
    /// K batches in flight, batch k stepping its slice of the `[M, N, 2]`
    /// `actions`, nothing sent yet.
    fn in_flight(batches: Vec<SendBatch>, actions: &[f32]) -> Result<Self> {
        let per = actions.len() / batches.len().max(1);
        let actions = actions.chunks(per.max(1)).map(<[f32]>::to_vec).collect();
        Ok(Stepper::InFlight(Pipeline {
            pool: InFlight::new(batches)?,
            actions,
            next: 0,
            to_send: 0,
        }))
    }

    /// Before a turn of `n` steps (the in-flight rows prime their batches).
    fn begin(&mut self, n: usize) -> Result<()> {
        match self {
            Stepper::InFlight(p) => p.begin(n),
            Stepper::Batch(..) | Stepper::Floor(_) => Ok(()),
        }
    }

    /// One step: of the batch, of the next batch of the pool, or a floor
    /// round trip.
    fn step(&mut self) -> Result<()> {
        match self {
            Stepper::Batch(b, actions) => b.step(actions).map(|_| ()).context("step"),
            Stepper::InFlight(p) => p.step(),
            Stepper::Floor(f) => f.round_trip().context("tcp-floor round trip"),
        }
    }
}

/// One transport and what its timed steps gave so far.
struct Run {
    name: &'static str,
    m: usize,
    /// Env-steps of one timed step: M, or M / K for the in-flight rows.
    per_step: usize,
    stepper: Stepper,
    steps: usize,
    /// Slept before each timed step, outside the timing.
    idle: Duration,
    lat_us: Vec<f64>,
    secs: f64,
    /// CPU seconds of the whole process (server, proxy, client) during the
    /// timed steps; `None` where `/proc/self/stat` cannot be read.
    cpu_s: Option<f64>,
    /// The same per thread name (see [`thread_cpu`]).
    threads: BTreeMap<String, f64>,
}

/// The command name and the CPU seconds (user + system) of one
/// `/proc/.../stat` line, whose utime and stime are the 12th and 13th
/// fields after the name (which may hold spaces), in ticks of 1/100 s
/// (Linux's `USER_HZ`).
fn parse_stat(stat: &str) -> Option<(&str, f64)> {
    let (l, r) = (stat.find('(')?, stat.rfind(')')?);
    let f: Vec<&str> = stat.get(r + 1..)?.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some((stat.get(l + 1..r)?, ticks as f64 / 100.0))
}

/// CPU seconds so far of each thread of this process, summed by name with
/// trailing numbers cut (`link-up-tx`, `rx`, ...); threads without a name of
/// their own carry the process's (`codimad`: rayon's pool, which steps
/// and packs), the calling thread (the clients) is `main`, the in-flight
/// pool's workers `inflight`.
fn thread_cpu() -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    let me = std::process::id().to_string();
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return out;
    };
    for e in dir.flatten() {
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else {
            continue;
        };
        let Some((comm, secs)) = parse_stat(&stat) else {
            continue;
        };
        let name = if e.file_name().to_string_lossy() == me {
            "main"
        } else {
            comm.trim_end_matches(|c: char| c.is_ascii_digit() || c == '-' || c == '_')
        };
        *out.entry(name.to_string()).or_insert(0.0) += secs;
    }
    out
}

/// CPU time (user + system) of this process so far, in seconds, exited
/// threads included.
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    parse_stat(&stat).map(|(_, secs)| secs)
}

/// The commands every row steps with.
fn bench_actions(batch: &(dyn EnvBatch + '_)) -> Vec<f32> {
    actions_for(
        batch.num_envs() * batch.n_robots(),
        batch.action_space().high,
    )
}

/// The bench's commands for `robots` robots in all (M × N) at `max` speed.
fn actions_for(robots: usize, max: f32) -> Vec<f32> {
    (0..robots * 2)
        .map(|i| ((i % 7) as f32 - 3.0) / 3.0 * max)
        .collect()
}

impl Run {
    fn batch(name: &'static str, batch: Box<dyn EnvBatch>, steps: usize) -> Result<Self> {
        let actions = bench_actions(batch.as_ref());
        let m = batch.num_envs();
        Self::new(name, m, Stepper::Batch(batch, actions), steps)
    }

    /// A row of K batches of `m / K` envs in flight, stepping the slices
    /// of the lockstep rows' actions for the same M envs.
    fn in_flight(
        name: &'static str,
        m: usize,
        batches: Vec<SendBatch>,
        steps: usize,
    ) -> Result<Self> {
        let k = batches.len().max(1);
        let (n, max) = batches
            .first()
            .map_or((0, 0.0), |b| (b.n_robots(), b.action_space().high));
        let stepper = Stepper::in_flight(batches, &actions_for(m * n, max))?;
        let mut run = Self::new(name, m, stepper, steps * k)?;
        run.per_step = m / k;
        Ok(run)
    }

    fn new(name: &'static str, m: usize, mut stepper: Stepper, steps: usize) -> Result<Self> {
        let warm = steps / 10 + 5;
        stepper.begin(warm).context("warm-up")?;
        for _ in 0..warm {
            stepper.step().context("warm-up")?;
        }
        Ok(Self {
            name,
            m,
            per_step: m,
            stepper,
            steps,
            idle: Duration::ZERO,
            lat_us: Vec::with_capacity(steps),
            secs: 0.0,
            cpu_s: Some(0.0),
            threads: BTreeMap::new(),
        })
    }

    /// Times `n` more steps (the rate counts the steps' own time only).
    fn time(&mut self, n: usize) -> Result<()> {
        let (cpu0, threads0) = (process_cpu_s(), thread_cpu());
        // Priming counts in the rate (not in a step's latency).
        let t = Instant::now();
        self.stepper.begin(n)?;
        self.secs += t.elapsed().as_secs_f64();
        for _ in 0..n {
            if !self.idle.is_zero() {
                std::thread::sleep(self.idle);
            }
            let t = Instant::now();
            self.stepper.step()?;
            let secs = t.elapsed().as_secs_f64();
            self.secs += secs;
            self.lat_us.push(secs * 1e6);
        }
        self.cpu_s = match (self.cpu_s, cpu0, process_cpu_s()) {
            (Some(total), Some(a), Some(b)) => Some(total + (b - a)),
            _ => None,
        };
        for (name, secs) in thread_cpu() {
            let before = threads0.get(&name).copied().unwrap_or(0.0);
            *self.threads.entry(name).or_insert(0.0) += secs - before;
        }
        Ok(())
    }

    fn result(mut self) -> serde_json::Value {
        self.lat_us.sort_by(f64::total_cmp);
        let env_steps = (self.lat_us.len() * self.per_step) as f64;
        let sps = env_steps / self.secs;
        // Idle sleeps (in-process-idle) fall outside `time`'s steps but
        // inside its CPU window; a sleep costs no CPU.
        let cpu_us = self.cpu_s.map(|c| c * 1e6 / env_steps);
        let (p50, p99) = (
            percentile(&self.lat_us, 0.5),
            percentile(&self.lat_us, 0.99),
        );
        serde_json::json!({
            "transport": self.name, "envs": self.m, "envs_per_request": self.per_step, "steps_per_s": sps, "p50_us": p50, "p99_us": p99,
            "cpu_us_per_env_step": cpu_us,
            "cpu_us_per_env_step_by_thread": self.threads.iter()
                .filter(|(_, s)| **s > 0.0)
                .map(|(n, s)| (n.clone(), serde_json::json!(s * 1e6 / env_steps)))
                .collect::<serde_json::Map<_, _>>(),
        })
    }
}

/// Bytes of one safetensors step answer of `req` with its views in `enc`
/// (after a step of the bench's actions).
fn answer_bytes(req: &CreateBatch, enc: ObsEncoding) -> Result<usize> {
    let mut b = LocalBatch::new(req.clone())?;
    let actions = bench_actions(&b);
    b.step(&actions)?;
    // As the server encodes it: from the simulation (velocity hints included).
    Ok(codimad_server::codec::encode_step_response(b.vec_env(), Format::Safetensors, enc)?.len())
}

/// The clients of the embedded server, through the shaped link when one
/// is asked for.
struct Clients {
    http: HttpClient,
    zenoh: ZenohClient,
    link: Option<LinkSpec>,
    _links: Vec<ShapedLink>,
    _server: BackgroundServer,
}

fn loopback_addr(s: &str) -> Result<std::net::SocketAddr> {
    s.parse()
        .with_context(|| format!("`{s}` is not a loopback socket address"))
}

impl Clients {
    fn connect(link: Option<LinkSpec>) -> Result<Self> {
        // Across a link, as between hosts: no shared memory.
        let shm = link.is_none();
        let server = BackgroundServer::spawn_with(BackgroundOptions {
            zenoh: Some(NetConfig {
                shared_memory: shm,
                ..NetConfig::peer(&["tcp/127.0.0.1:0"], &[])
            }),
            ..BackgroundOptions::default()
        })
        .context("cannot start the embedded server")?;
        let endpoint = server
            .zenoh_endpoint
            .clone()
            .context("the embedded server has no zenoh endpoint")?;
        let (mut url, mut zendpoint, mut links) = (server.url(), endpoint.clone(), Vec::new());
        if let Some(spec) = link {
            let http_up = loopback_addr(url.trim_start_matches("http://").trim_end_matches('/'))?;
            let zenoh_up = loopback_addr(endpoint.trim_start_matches("tcp/"))?;
            let (h, z) = (
                ShapedLink::start(http_up, spec)?,
                ShapedLink::start(zenoh_up, spec)?,
            );
            url = format!("http://{}", h.addr());
            zendpoint = format!("tcp/{}", z.addr());
            links = vec![h, z];
        }
        let net = NetConfig {
            shared_memory: shm,
            ..NetConfig::client(&[&zendpoint])
        };
        let session =
            codimad_client::open_session(&net).context("cannot open the zenoh session")?;
        let zenoh = ZenohClient::connect(
            session,
            server.service.server_id(),
            None,
            Duration::from_secs(30),
        )
        .context("cannot reach the embedded server over zenoh")?;
        Ok(Self {
            http: HttpClient::new(&url),
            zenoh,
            link,
            _links: links,
            _server: server,
        })
    }

    /// The M envs of `req` as `k` sessions of M / k over `t`'s transport:
    /// session j holds envs j·M/k.. of the lockstep batch (its seeds start
    /// there), so the in-flight rows play the same episodes as the others.
    fn parts(&self, t: Transport, req: &CreateBatch, k: usize) -> Result<Vec<SendBatch>> {
        let per = req.num_envs / k.max(1);
        (0..k)
            .map(|j| -> Result<SendBatch> {
                let part = CreateBatch {
                    num_envs: per,
                    seed: req.seed.wrapping_add((j * per) as u64),
                    ..req.clone()
                };
                let st = Format::Safetensors;
                Ok(match t {
                    Transport::HttpPackedInflight => Box::new(self.http.create(&part, st)?),
                    _ => Box::new(self.zenoh.create(&part, st)?),
                })
            })
            .collect()
    }

    /// The row of `t` for batches of `req`, `n` timed steps (`k` sessions
    /// in flight for the in-flight rows).
    fn run(&self, t: Transport, req: &CreateBatch, n: usize, k: usize) -> Result<Run> {
        let packed = CreateBatch {
            obs_encoding: ObsEncoding::Packed,
            ..req.clone()
        };
        let st = Format::Safetensors;
        let batch: Box<dyn EnvBatch> = match t {
            Transport::InProcess | Transport::InProcessIdle => {
                Box::new(LocalBatch::new(req.clone())?)
            }
            Transport::HttpJson => Box::new(self.http.create(req, Format::Json)?),
            Transport::HttpBinary => Box::new(self.http.create(req, st)?),
            Transport::HttpPacked => Box::new(self.http.create(&packed, st)?),
            Transport::Zenoh => Box::new(self.zenoh.create(req, st)?),
            Transport::ZenohPacked => Box::new(self.zenoh.create(&packed, st)?),
            Transport::ZenohJson => Box::new(self.zenoh.create(req, Format::Json)?),
            Transport::HttpPackedInflight | Transport::ZenohPackedInflight => {
                let batches = self.parts(t, &packed, k)?;
                return Run::in_flight(t.name(), req.num_envs, batches, n);
            }
            Transport::TcpFloor | Transport::TcpFloorPacked => {
                let enc = match t {
                    Transport::TcpFloor => ObsEncoding::F32,
                    _ => ObsEncoding::Packed,
                };
                let floor = TcpFloor::start(answer_bytes(req, enc)?, self.link)?;
                return Run::new(t.name(), req.num_envs, Stepper::Floor(floor), n);
            }
        };
        Run::batch(t.name(), batch, n)
    }
}

/// Runs the benchmark.
pub fn run(a: TransportBenchArgs) -> Result<()> {
    let sizes = match a.envs {
        Some(0) => anyhow::bail!("--envs must be at least 1"),
        Some(m) => vec![m],
        None => vec![1, 64],
    };
    if a.steps == Some(0) {
        anyhow::bail!("--steps must be at least 1");
    }
    let clients = Clients::connect(a.link)?;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_default();
    let link = a.link.map_or("loopback, no shaping".to_string(), |l| {
        format!("shaped link {l}")
    });
    println!(
        "task {}, student view, server in this process ({link}), RAYON_NUM_THREADS={threads}",
        a.task
    );
    let mut results = Vec::new();
    for m in sizes {
        let req = CreateBatch::new(a.task, m);
        let (f32_bytes, packed_bytes) = (
            answer_bytes(&req, ObsEncoding::F32)?,
            answer_bytes(&req, ObsEncoding::Packed)?,
        );
        println!(
            "M={m}: step answer {:.0} bytes per env-step in f32, {:.0} packed ({:.1}x smaller)",
            f32_bytes as f64 / m as f64,
            packed_bytes as f64 / m as f64,
            f32_bytes as f64 / packed_bytes as f64
        );
        for r in rows_at(&a, &clients, &req)? {
            println!(
                "{:<22} M={m:<4} {:>10.0} env-steps/s  p50 {:>8.0} us  p99 {:>8.0} us  cpu {:>6.1} us/env-step",
                r["transport"].as_str().unwrap_or(""),
                r["steps_per_s"].as_f64().unwrap_or(0.0),
                r["p50_us"].as_f64().unwrap_or(0.0),
                r["p99_us"].as_f64().unwrap_or(0.0),
                r["cpu_us_per_env_step"].as_f64().unwrap_or(f64::NAN),
            );
            if a.threads {
                print_threads(&r);
            }
            results.push(r);
        }
        print_ratios(&results, m);
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({ "link": a.link.map(|l| l.to_string()), "results": results })
        );
    }
    Ok(())
}

/// Every wanted row at the M of `req`, timed in interleaved rounds.
fn rows_at(
    a: &TransportBenchArgs,
    clients: &Clients,
    req: &CreateBatch,
) -> Result<Vec<serde_json::Value>> {
    let m = req.num_envs;
    let k = a.in_flight as usize;
    // A shaped link is slow per step: fewer steps by default.
    let default = if a.link.is_some() { 1000 } else { 3000 };
    let steps = a
        .steps
        .unwrap_or((default / m.max(1)).clamp(default / 10, default));
    let mut runs = Vec::new();
    for t in Transport::value_variants()
        .iter()
        .copied()
        .filter(|t| a.only.is_empty() || a.only.contains(t))
    {
        if t.is_inflight() && !m.is_multiple_of(k) {
            println!(
                "{}: left out at M={m} (not a multiple of --in-flight {k})",
                t.name()
            );
            continue;
        }
        let n = if t.is_json() {
            (steps / 4).max(20)
        } else {
            steps
        };
        let mut run = clients.run(t, req, n, k)?;
        if t == Transport::InProcessIdle {
            run.idle = Duration::from_micros(a.idle_us);
        }
        runs.push(run);
    }
    // Interleaved: every transport gets a slice of every round, so a
    // slow spell of the machine falls on all of them alike.
    let rounds = a.rounds as usize;
    for round in 0..rounds {
        for r in &mut runs {
            let done = r.steps * round / rounds;
            r.time(r.steps * (round + 1) / rounds - done)?;
        }
    }
    Ok(runs.into_iter().map(Run::result).collect())
}

/// One row's CPU by thread, largest first, in µs per env-step.
fn print_threads(r: &serde_json::Value) {
    let mut by: Vec<(String, f64)> = r["cpu_us_per_env_step_by_thread"]
        .as_object()
        .map(|m| {
            m.iter()
                .map(|(k, v)| (k.clone(), v.as_f64().unwrap_or(0.0)))
                .collect()
        })
        .unwrap_or_default();
    by.sort_by(|a, b| b.1.total_cmp(&a.1));
    let parts: Vec<String> = by.iter().map(|(k, v)| format!("{k} {v:.1}")).collect();
    println!("    cpu by thread (us/env-step): {}", parts.join(", "));
}

/// How each transport compares with in-process at M = `m`, and the most a
/// TCP transport could reach (the bare TCP floor).
fn print_ratios(results: &[serde_json::Value], m: usize) {
    let base = results
        .iter()
        .find(|r| r["transport"] == "in-process" && r["envs"] == m)
        .and_then(|r| r["steps_per_s"].as_f64());
    let base_cpu = results
        .iter()
        .find(|r| r["transport"] == "in-process" && r["envs"] == m)
        .and_then(|r| r["cpu_us_per_env_step"].as_f64());
    if let Some(base) = base {
        for r in results.iter().filter(|r| {
            r["envs"] == m && r["transport"] != "in-process" && r["transport"] != "tcp-floor"
        }) {
            // With server, link and client on this host's cores, a row
            // whose env-step costs c CPU reaches at most base_cpu / c of
            // in-process (which keeps the cores busy with the step alone).
            let cpu = match (base_cpu, r["cpu_us_per_env_step"].as_f64()) {
                (Some(b), Some(c)) if b > 0.0 && c > 0.0 => {
                    format!(" (CPU {c:.1} us/env-step, {:.2}x in-process's)", c / b)
                }
                _ => String::new(),
            };
            println!(
                "  {:<22} {:>5.1} % of in-process at M={m}{cpu}",
                r["transport"].as_str().unwrap_or(""),
                100.0 * r["steps_per_s"].as_f64().unwrap_or(0.0) / base
            );
        }
        let floor = results
            .iter()
            .find(|r| r["transport"] == "tcp-floor" && r["envs"] == m)
            .and_then(|r| r["steps_per_s"].as_f64());
        if let Some(floor) = floor {
            // Per-step times add: the in-process step, then the answer's
            // trip over TCP.
            let (t_step, t_tcp) = (m as f64 / base, m as f64 / floor);
            println!(
                "  a TCP transport can reach at most {:.1} % of in-process at M={m} \
                 (step {:.0} us + bare TCP round trip {:.0} us)",
                100.0 * t_step / (t_step + t_tcp),
                t_step * 1e6,
                t_tcp * 1e6
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    /// A thread that keeps a core busy shows under its name, trailing
    /// number cut, with about the CPU it used; the process total has it too.
    #[test]
    fn thread_cpu_names_a_busy_thread() {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let busy = std::thread::Builder::new()
            .name("busy-7".into())
            .spawn(move || {
                let mut x = 0u64;
                while !s.load(Ordering::Relaxed) {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                }
                x
            })
            .unwrap();
        let before = process_cpu_s().unwrap();
        // Until the thread has used 50 ms of CPU (10 s at most: a loaded
        // machine gives it less than a core).
        let t = Instant::now();
        let mut by = thread_cpu();
        while by.get("busy").copied().unwrap_or(0.0) < 0.05 && t.elapsed().as_secs() < 10 {
            std::thread::sleep(Duration::from_millis(50));
            by = thread_cpu();
        }
        let after = process_cpu_s().unwrap();
        stop.store(true, Ordering::Relaxed);
        busy.join().unwrap();
        let got = by.get("busy").copied().unwrap_or(0.0);
        assert!(got >= 0.05, "busy thread: {got} s of CPU, threads {by:?}");
        assert!(by.contains_key("main"), "{by:?}");
        assert!(after - before >= 0.04, "process: {} s", after - before);
    }
}
