//! Shared helpers of the client's end-to-end tests: a server on
//! `127.0.0.1:0` in a background runtime, stopped on drop.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::thread::JoinHandle;

use codimad_server::http::{serve, AppState};
use codimad_server::{Limits, Service};

/// A running server; dropping it shuts it down and joins its thread.
pub struct TestServer {
    pub addr: SocketAddr,
    pub service: Service,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl TestServer {
    /// The base URL, `http://127.0.0.1:PORT`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts a server with default limits and no token.
pub fn start_server() -> TestServer {
    start_server_with(Limits::default(), None)
}

/// Starts a server with the given limits and token.
pub fn start_server_with(limits: Limits, token: Option<&str>) -> TestServer {
    let service = Service::new(limits);
    let state = AppState::new(service.clone()).with_token(token.map(str::to_string));
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("tokio runtime");
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .expect("bind 127.0.0.1:0");
            addr_tx
                .send(listener.local_addr().expect("local addr"))
                .expect("send addr");
            serve(listener, state, async {
                let _ = stop_rx.await;
            })
            .await
            .expect("serve");
        });
    });
    let addr = addr_rx.recv().expect("server address");
    TestServer {
        addr,
        service,
        stop: Some(stop_tx),
        thread: Some(thread),
    }
}

/// A small deterministic generator (SplitMix64) for action sequences.
pub struct Mix(pub u64);

impl Mix {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-a, a).
    pub fn sym(&mut self, a: f32) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * a
    }

    /// `len` actions in [-a, a).
    pub fn actions(&mut self, len: usize, a: f32) -> Vec<f32> {
        (0..len).map(|_| self.sym(a)).collect()
    }
}
