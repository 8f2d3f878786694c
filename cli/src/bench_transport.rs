//! `codimad bench transport`: steps/s and round-trip latency of every
//! back end of `EnvBatch` (in-process, HTTP-JSON, HTTP-binary, zenoh, each
//! binary one also with the `packed` observation encoding) on a server
//! embedded in this process (loopback, its own runtime), so client and
//! server share the machine's cores as on one host. With `--link
//! RATE[,DELAY]` the network transports go through a shaping proxy on
//! loopback ([`crate::link`]), as across a real link.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use clap::ValueEnum;
use codimad_client::{EnvBatch, Format, HttpClient, LocalBatch, ObsEncoding, ZenohClient};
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
            Transport::TcpFloor => "tcp-floor",
            Transport::TcpFloorPacked => "tcp-floor-packed",
        }
    }

    fn is_json(self) -> bool {
        matches!(self, Transport::HttpJson | Transport::ZenohJson)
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

/// What a run steps: a batch through one back end, or the TCP floor.
enum Stepper {
    Batch(Box<dyn EnvBatch>, Vec<f32>),
    Floor(TcpFloor),
}

impl Stepper {
    fn step(&mut self) -> Result<()> {
        match self {
            Stepper::Batch(b, actions) => b.step(actions).map(|_| ()).context("step"),
            Stepper::Floor(f) => f.round_trip().context("tcp-floor round trip"),
        }
    }
}

/// One transport and what its timed steps gave so far.
struct Run {
    name: &'static str,
    m: usize,
    stepper: Stepper,
    steps: usize,
    /// Slept before each timed step, outside the timing.
    idle: Duration,
    lat_us: Vec<f64>,
    secs: f64,
}

/// The commands every row steps with.
fn bench_actions(batch: &dyn EnvBatch) -> Vec<f32> {
    let len = batch.num_envs() * batch.n_robots() * 2;
    let max = batch.action_space().high;
    (0..len)
        .map(|i| ((i % 7) as f32 - 3.0) / 3.0 * max)
        .collect()
}

impl Run {
    fn batch(name: &'static str, batch: Box<dyn EnvBatch>, steps: usize) -> Result<Self> {
        let actions = bench_actions(batch.as_ref());
        let m = batch.num_envs();
        Self::new(name, m, Stepper::Batch(batch, actions), steps)
    }

    fn new(name: &'static str, m: usize, mut stepper: Stepper, steps: usize) -> Result<Self> {
        for _ in 0..steps / 10 + 5 {
            stepper.step().context("warm-up")?;
        }
        Ok(Self {
            name,
            m,
            stepper,
            steps,
            idle: Duration::ZERO,
            lat_us: Vec::with_capacity(steps),
            secs: 0.0,
        })
    }

    /// Times `n` more steps (the rate counts the steps' own time only).
    fn time(&mut self, n: usize) -> Result<()> {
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
        Ok(())
    }

    fn result(mut self) -> serde_json::Value {
        self.lat_us.sort_by(f64::total_cmp);
        let sps = (self.lat_us.len() * self.m) as f64 / self.secs;
        let (p50, p99) = (
            percentile(&self.lat_us, 0.5),
            percentile(&self.lat_us, 0.99),
        );
        serde_json::json!({
            "transport": self.name, "envs": self.m, "steps_per_s": sps, "p50_us": p50, "p99_us": p99,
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

    /// The row of `t` for batches of `req`, `n` timed steps.
    fn run(&self, t: Transport, req: &CreateBatch, n: usize) -> Result<Run> {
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
    let wanted = |t: Transport| a.only.is_empty() || a.only.contains(&t);
    let sizes = match a.envs {
        Some(0) => anyhow::bail!("--envs must be at least 1"),
        Some(m) => vec![m],
        None => vec![1, 64],
    };
    let clients = Clients::connect(a.link)?;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_default();
    let link = a.link.map_or("loopback, no shaping".to_string(), |l| {
        format!("shaped link {l}")
    });
    println!(
        "task {}, student view, server in this process ({link}), RAYON_NUM_THREADS={threads}",
        a.task
    );
    let idle = Duration::from_micros(a.idle_us);
    let mut results = Vec::new();
    for m in sizes {
        // A shaped link is slow per step: fewer steps by default.
        let default = if a.link.is_some() { 1000 } else { 3000 };
        let steps = a
            .steps
            .unwrap_or((default / m.max(1)).clamp(default / 10, default));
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
        let mut runs = Vec::new();
        for t in Transport::value_variants()
            .iter()
            .copied()
            .filter(|t| wanted(*t))
        {
            let n = if t.is_json() {
                (steps / 4).max(20)
            } else {
                steps
            };
            let mut run = clients.run(t, &req, n)?;
            if t == Transport::InProcessIdle {
                run.idle = idle;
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
        for r in runs {
            let r = r.result();
            println!(
                "{:<12} M={m:<4} {:>10.0} env-steps/s  p50 {:>8.0} us  p99 {:>8.0} us",
                r["transport"].as_str().unwrap_or(""),
                r["steps_per_s"].as_f64().unwrap_or(0.0),
                r["p50_us"].as_f64().unwrap_or(0.0),
                r["p99_us"].as_f64().unwrap_or(0.0),
            );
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

/// How each transport compares with in-process at M = `m`, and the most a
/// TCP transport could reach (the bare TCP floor).
fn print_ratios(results: &[serde_json::Value], m: usize) {
    let base = results
        .iter()
        .find(|r| r["transport"] == "in-process" && r["envs"] == m)
        .and_then(|r| r["steps_per_s"].as_f64());
    if let Some(base) = base {
        for r in results.iter().filter(|r| {
            r["envs"] == m && r["transport"] != "in-process" && r["transport"] != "tcp-floor"
        }) {
            println!(
                "  {:<12} {:>5.1} % of in-process at M={m}",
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
