//! Shared helpers of the client's end-to-end tests: a server on
//! `127.0.0.1:0` in a background runtime, stopped on drop.

#![allow(dead_code)]

use codimad_server::http::BackgroundServer;
use codimad_server::Limits;

/// The shared loopback server of the tests (stopped on drop).
pub type TestServer = BackgroundServer;

/// Starts a server with default limits and no token.
pub fn start_server() -> TestServer {
    start_server_with(Limits::default(), None)
}

/// Starts a server with the given limits and token.
pub fn start_server_with(limits: Limits, token: Option<&str>) -> TestServer {
    BackgroundServer::spawn(limits, token).expect("start a loopback server")
}

/// A small deterministic generator (SplitMix64) for action sequences.
pub struct Mix(pub u64);

impl Mix {
    pub fn next_u64(&mut self) -> u64 {
        codimad_sim::rng::splitmix64(&mut self.0)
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

/// Starts a server on HTTP and zenoh (a peer on a free loopback port).
pub fn start_dual_server_with(limits: Limits, token: Option<&str>) -> TestServer {
    BackgroundServer::spawn_with(codimad_server::http::BackgroundOptions {
        limits,
        token: token.map(str::to_string),
        server_id: None,
        zenoh: Some(codimad_server::zenoh::NetConfig::peer(
            &["tcp/127.0.0.1:0"],
            &[],
        )),
    })
    .expect("start a loopback HTTP + zenoh server")
}

/// Starts a server on HTTP and zenoh with default limits and no token.
pub fn start_dual_server() -> TestServer {
    start_dual_server_with(Limits::default(), None)
}

/// A zenoh session in client mode connected to `server`'s zenoh listener.
pub fn zenoh_session(server: &TestServer) -> zenoh::Session {
    let ep = server
        .zenoh_endpoint
        .as_deref()
        .expect("server serves zenoh");
    codimad_client::open_session(&codimad_server::zenoh::NetConfig::client(&[ep]))
        .expect("open a zenoh client session")
}

/// A zenoh client of `server`, its keys routed.
pub fn zenoh_client(server: &TestServer, token: Option<&str>) -> codimad_client::ZenohClient {
    codimad_client::ZenohClient::connect(
        zenoh_session(server),
        server.service.server_id(),
        token.map(str::to_string),
        std::time::Duration::from_secs(10),
    )
    .expect("reach the server over zenoh")
}
