//! `codimad bench transport`: steps/s and round-trip latency of every
//! back end of `EnvBatch` (in-process, HTTP-JSON, HTTP-binary, zenoh) on a
//! server embedded in this process (loopback, its own runtime), so client
//! and server share the machine's cores as on one host.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use codimad_client::{EnvBatch, Format, HttpClient, LocalBatch, ZenohClient};
use codimad_server::http::{BackgroundOptions, BackgroundServer};
use codimad_server::zenoh::NetConfig;
use codimad_server::CreateBatch;
use codimad_sim::TaskKind;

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
    /// Only these transports (comma separated): in-process, http-json,
    /// http-binary, zenoh, zenoh-json, tcp-floor (a bare loopback TCP round
    /// trip of the step answer's size: the floor of any TCP transport).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// The timed steps of each transport are split over this many rounds,
    /// every transport taking its turn in each (so that a slow spell of a
    /// shared machine does not fall on one transport only).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    rounds: u32,
    /// Print one JSON object `{"results": [...]}` as the last line.
    #[arg(long)]
    json: bool,
}

const TRANSPORTS: [&str; 6] = [
    "in-process",
    "http-json",
    "http-binary",
    "zenoh",
    "zenoh-json",
    "tcp-floor",
];

/// The floor of any TCP transport: a 64-byte request out and an answer of
/// the step's size back over a plain loopback socket (no HTTP, no codec, a
/// buffer kept between steps), answered by a thread of this process.
struct TcpFloor {
    stream: TcpStream,
    answer: Vec<u8>,
}

impl TcpFloor {
    fn start(bytes: usize) -> Result<Self> {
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
        let stream = TcpStream::connect(addr).context("tcp-floor: connect")?;
        stream.set_nodelay(true)?;
        Ok(Self {
            stream,
            answer: vec![0u8; bytes],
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
    lat_us: Vec<f64>,
    secs: f64,
}

impl Run {
    fn batch(name: &'static str, batch: Box<dyn EnvBatch>, steps: usize) -> Result<Self> {
        let len = batch.num_envs() * batch.n_robots() * 2;
        let max = batch.action_space().high;
        let actions: Vec<f32> = (0..len)
            .map(|i| ((i % 7) as f32 - 3.0) / 3.0 * max)
            .collect();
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
            lat_us: Vec::with_capacity(steps),
            secs: 0.0,
        })
    }

    /// Times `n` more steps.
    fn time(&mut self, n: usize) -> Result<()> {
        let t0 = Instant::now();
        for _ in 0..n {
            let t = Instant::now();
            self.stepper.step()?;
            self.lat_us.push(t.elapsed().as_secs_f64() * 1e6);
        }
        self.secs += t0.elapsed().as_secs_f64();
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

/// Bytes of one safetensors step answer of `req` (what the floor carries).
fn answer_bytes(req: &CreateBatch) -> Result<usize> {
    let mut b = LocalBatch::new(req.clone())?;
    let actions = vec![0.0; b.num_envs() * b.n_robots() * 2];
    let out = b.step(&actions)?;
    Ok(codimad_server::codec::encode_step_output(&out, Format::Safetensors)?.len())
}

/// Runs the benchmark.
pub fn run(a: TransportBenchArgs) -> Result<()> {
    for t in &a.only {
        anyhow::ensure!(
            TRANSPORTS.contains(&t.as_str()),
            "unknown transport `{t}` in --only (one of {})",
            TRANSPORTS.join(", ")
        );
    }
    let wanted = |t: &str| a.only.is_empty() || a.only.iter().any(|o| o == t);
    let sizes = match a.envs {
        Some(0) => anyhow::bail!("--envs must be at least 1"),
        Some(m) => vec![m],
        None => vec![1, 64],
    };
    let server = BackgroundServer::spawn_with(BackgroundOptions {
        zenoh: Some(NetConfig::peer(&["tcp/127.0.0.1:0"], &[])),
        ..BackgroundOptions::default()
    })
    .context("cannot start the embedded server")?;
    let http = HttpClient::new(&server.url());
    let endpoint = server
        .zenoh_endpoint
        .clone()
        .context("the embedded server has no zenoh endpoint")?;
    let session = codimad_client::open_session(&NetConfig::client(&[&endpoint]))
        .context("cannot open the zenoh session")?;
    let zenoh = ZenohClient::connect(
        session,
        server.service.server_id(),
        None,
        Duration::from_secs(10),
    )
    .context("cannot reach the embedded server over zenoh")?;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_default();
    println!(
        "task {}, student view, server in this process (loopback), RAYON_NUM_THREADS={threads}",
        a.task
    );
    let mut results = Vec::new();
    for m in sizes {
        let steps = a.steps.unwrap_or((3000 / m.max(1)).clamp(300, 3000));
        let req = CreateBatch::new(a.task, m);
        let mut runs = Vec::new();
        for name in TRANSPORTS.iter().copied().filter(|t| wanted(t)) {
            let n = if name.ends_with("json") {
                (steps / 4).max(20)
            } else {
                steps
            };
            let run = match name {
                "in-process" => Run::batch(name, Box::new(LocalBatch::new(req.clone())?), n)?,
                "http-json" => Run::batch(name, Box::new(http.create(&req, Format::Json)?), n)?,
                "http-binary" => {
                    Run::batch(name, Box::new(http.create(&req, Format::Safetensors)?), n)?
                }
                "zenoh" => Run::batch(name, Box::new(zenoh.create(&req, Format::Safetensors)?), n)?,
                "zenoh-json" => Run::batch(name, Box::new(zenoh.create(&req, Format::Json)?), n)?,
                "tcp-floor" => {
                    let floor = TcpFloor::start(answer_bytes(&req)?)?;
                    Run::new(name, m, Stepper::Floor(floor), n)?
                }
                _ => unreachable!("checked above"),
            };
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
        println!("{}", serde_json::json!({ "results": results }));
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
