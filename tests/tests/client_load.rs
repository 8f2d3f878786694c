//! 16 concurrent clients x 500 steps on one server, over HTTP and over
//! zenoh: no errors, and every session's trajectory is bitwise that of its
//! own in-process twin (no cross-talk between sessions).

mod util;

use std::time::Instant;

use codimad_client::{EnvBatch, Format, HttpClient, LocalBatch};
use codimad_server::CreateBatch;
use codimad_server::Limits;
use codimad_sim::TaskKind;
use util::{start_dual_server_with, zenoh_client, Mix};

const CLIENTS: usize = 16;
const STEPS: usize = 500;

#[derive(Clone, Copy, Debug)]
enum Transport {
    Http,
    Zenoh,
}

#[test]
fn sixteen_http_clients_by_five_hundred_steps() {
    load(Transport::Http);
}

#[test]
fn sixteen_zenoh_clients_by_five_hundred_steps() {
    load(Transport::Zenoh);
}

fn load(transport: Transport) {
    let server = std::sync::Arc::new(start_dual_server_with(Limits::default(), None));
    let url = server.url();
    let t0 = Instant::now();
    let handles: Vec<_> = (0..CLIENTS)
        .map(|c| {
            let url = url.clone();
            let server = server.clone();
            std::thread::spawn(move || {
                let task = TaskKind::ALL[c % 3];
                let mut req = CreateBatch::new(task, 2);
                req.seed = 1000 + c as u64;
                let fmt = if c % 4 == 3 {
                    Format::Json
                } else {
                    Format::Safetensors
                };
                let mut remote: Box<dyn EnvBatch> = match transport {
                    Transport::Http => Box::new(HttpClient::new(&url).create(&req, fmt).unwrap()),
                    Transport::Zenoh => {
                        Box::new(zenoh_client(&server, None).create(&req, fmt).unwrap())
                    }
                };
                let mut local = LocalBatch::new(req).unwrap();
                let mut rng = Mix(c as u64);
                let len = remote.num_envs() * remote.n_robots() * 2;
                for t in 0..STEPS {
                    let a = rng.actions(len, 50.0);
                    let r = remote
                        .step(&a)
                        .unwrap_or_else(|e| panic!("client {c} step {t}: {e}"));
                    let l = local.step(&a).unwrap();
                    assert_eq!(r, l, "client {c} step {t}: cross-talk or divergence");
                }
                drop(remote); // closes the session
            })
        })
        .collect();
    for h in handles {
        h.join().expect("a client failed");
    }
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "{transport:?}: {CLIENTS} clients x {STEPS} steps in {dt:.2} s ({:.0} steps/s, each checked in-process too)",
        (CLIENTS * STEPS) as f64 / dt
    );
    assert_eq!(server.service.session_count(), 0);
}
