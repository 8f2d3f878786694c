//! Steps/s and round-trip latency of the back ends of `EnvBatch`:
//! in-process, HTTP with safetensors bodies, HTTP with JSON bodies, at
//! M = 1 and M = 64 (coverage, student view, N = 3).
//!
//! `cargo run --release -p codimad-client --example transport_bench [-- --quick]`
//!
//! The server runs in this process on 127.0.0.1:0 (its own tokio runtime),
//! so client and server share the machine's cores, as on one host.

use std::time::Instant;

use codimad_client::{EnvBatch, Format, HttpClient, LocalBatch};
use codimad_server::http::{serve, AppState};
use codimad_server::{CreateBatch, Service};
use codimad_sim::TaskKind;

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn measure(name: &str, b: &mut dyn EnvBatch, steps: usize) -> serde_json::Value {
    let m = b.num_envs();
    let len = m * b.n_robots() * 2;
    let actions: Vec<f32> = (0..len).map(|i| ((i % 7) as f32 - 3.0) * 10.0).collect();
    for _ in 0..steps / 10 + 5 {
        b.step(&actions).expect("warm-up step");
    }
    let mut lat = Vec::with_capacity(steps);
    let t0 = Instant::now();
    for _ in 0..steps {
        let t = Instant::now();
        b.step(&actions).expect("step");
        lat.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let dt = t0.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    let sps = (steps * m) as f64 / dt;
    let (p50, p99) = (percentile(&lat, 0.5), percentile(&lat, 0.99));
    println!("{name:<12} M={m:<3} {sps:>10.0} env-steps/s  p50 {p50:>8.0} us  p99 {p99:>8.0} us");
    serde_json::json!({"transport": name, "envs": m, "steps_per_s": sps, "p50_us": p50, "p99_us": p99})
}

fn main() -> anyhow::Result<()> {
    let quick = std::env::args().any(|a| a == "--quick");
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let server = std::thread::spawn(move || -> anyhow::Result<()> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()?;
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
            addr_tx.send(listener.local_addr()?)?;
            serve(listener, AppState::new(Service::default()), async {
                let _ = stop_rx.await;
            })
            .await?;
            Ok(())
        })
    });
    let url = format!("http://{}", addr_rx.recv()?);
    let client = HttpClient::new(&url);
    let mut results = Vec::new();
    for m in [1usize, 64] {
        let steps = match (m, quick) {
            (1, false) => 3000,
            (1, true) => 300,
            (_, false) => 200,
            (_, true) => 30,
        };
        let req = CreateBatch::new(TaskKind::Coverage, m);
        results.push(measure(
            "in-process",
            &mut LocalBatch::new(req.clone())?,
            steps,
        ));
        results.push(measure(
            "http-binary",
            &mut client.create(&req, Format::Safetensors)?,
            steps,
        ));
        results.push(measure(
            "http-json",
            &mut client.create(&req, Format::Json)?,
            steps / 4,
        ));
    }
    println!("{}", serde_json::json!({ "results": results }));
    let _ = stop_tx.send(());
    server
        .join()
        .map_err(|_| anyhow::anyhow!("server thread panicked"))??;
    Ok(())
}
