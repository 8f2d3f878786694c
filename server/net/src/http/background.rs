//! A server on `127.0.0.1` (a free port unless told) in a background
//! thread with its own runtime, stopped and joined on drop: for tests,
//! examples and embedding the server in a synchronous program (the
//! `codimad` workers use it as the "embedded server", `codimad watch` for
//! its viewer). With [`BackgroundOptions::zenoh`] it also answers on a zenoh
//! session (feature `zenoh`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::thread::JoinHandle;

use crate::http::{serve, AppState};
use crate::{Limits, Service};

/// What a background server serves.
#[derive(Clone, Debug, Default)]
pub struct BackgroundOptions {
    /// Limits of the service.
    pub limits: Limits,
    /// Bearer token required on both transports.
    pub token: Option<String>,
    /// The server id (random when `None`); it names the zenoh keys.
    pub server_id: Option<String>,
    /// Also serve on a zenoh session with this config.
    #[cfg(feature = "zenoh")]
    pub zenoh: Option<crate::zenoh::NetConfig>,
}

/// The viewer's settings of a background server (apart from
/// [`BackgroundOptions`], which callers spell out field by field).
#[derive(Clone, Debug, Default)]
pub struct ViewerOptions {
    /// Loopback port to listen on (0: any free port).
    pub port: u16,
    /// Folder whose replay files the viewer lists.
    pub replays: Option<PathBuf>,
}

/// A running loopback server; dropping it shuts it down and joins its thread.
pub struct BackgroundServer {
    /// The bound address (`127.0.0.1:PORT`).
    pub addr: SocketAddr,
    /// The service behind it (to inspect sessions).
    pub service: Service,
    /// The first TCP locator of the zenoh session, e.g. `tcp/127.0.0.1:PORT`,
    /// when it serves zenoh and listens.
    pub zenoh_endpoint: Option<String>,
    stop: Option<tokio::sync::watch::Sender<bool>>,
    thread: Option<JoinHandle<()>>,
}

type Bound = std::io::Result<(SocketAddr, Option<String>)>;

impl BackgroundServer {
    /// Starts an HTTP server on a free loopback port with `limits` and an
    /// optional token.
    pub fn spawn(limits: Limits, token: Option<&str>) -> std::io::Result<Self> {
        Self::spawn_with(BackgroundOptions {
            limits,
            token: token.map(str::to_string),
            ..BackgroundOptions::default()
        })
    }

    /// Starts a server with `opts`: HTTP on a free loopback port, and zenoh
    /// when asked.
    pub fn spawn_with(opts: BackgroundOptions) -> std::io::Result<Self> {
        Self::spawn_with_viewer(opts, ViewerOptions::default())
    }

    /// Starts a server with `opts` on `127.0.0.1:viewer.port`, its viewer
    /// listing the replays of `viewer.replays` (what `codimad watch` runs).
    pub fn spawn_with_viewer(
        opts: BackgroundOptions,
        viewer: ViewerOptions,
    ) -> std::io::Result<Self> {
        let service = match &opts.server_id {
            Some(id) => Service::with_server_id(opts.limits.clone(), id.clone()),
            None => Service::new(opts.limits.clone()),
        }
        .with_token(opts.token.clone());
        let state = AppState::new(service.clone()).with_replays(viewer.replays.clone());
        let port = viewer.port;
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let (addr_tx, addr_rx) = std::sync::mpsc::channel::<Bound>();
        let thread = std::thread::spawn(move || {
            let rt = match tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    let _ = addr_tx.send(Err(e));
                    return;
                }
            };
            rt.block_on(run(opts, port, state, addr_tx, stop_rx));
        });
        let (addr, zenoh_endpoint) = addr_rx
            .recv()
            .map_err(|_| std::io::Error::other("server thread exited before binding"))??;
        Ok(Self {
            addr,
            service,
            zenoh_endpoint,
            stop: Some(stop_tx),
            thread: Some(thread),
        })
    }

    /// The base URL, `http://127.0.0.1:PORT`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

async fn stopped(mut rx: tokio::sync::watch::Receiver<bool>) {
    // An error means the sender is gone: stop as well.
    let _ = rx.wait_for(|s| *s).await;
}

async fn run(
    opts: BackgroundOptions,
    port: u16,
    state: AppState,
    addr_tx: std::sync::mpsc::Sender<Bound>,
    stop_rx: tokio::sync::watch::Receiver<bool>,
) {
    let listener = match tokio::net::TcpListener::bind(("127.0.0.1", port)).await {
        Ok(l) => l,
        Err(e) => {
            let _ = addr_tx.send(Err(e));
            return;
        }
    };
    let addr = match listener.local_addr() {
        Ok(a) => a,
        Err(e) => {
            let _ = addr_tx.send(Err(e));
            return;
        }
    };
    #[cfg(feature = "zenoh")]
    let zenoh = match &opts.zenoh {
        None => None,
        Some(net) => match crate::zenoh::open(net).await {
            Ok(z) => Some(z),
            Err(e) => {
                let _ = addr_tx.send(Err(std::io::Error::other(e)));
                return;
            }
        },
    };
    #[cfg(feature = "zenoh")]
    let endpoint = zenoh.as_ref().and_then(|(_, e)| e.clone());
    #[cfg(not(feature = "zenoh"))]
    let endpoint = None;
    let _ = addr_tx.send(Ok((addr, endpoint)));
    let http = async {
        if let Err(e) = serve(listener, state.clone(), stopped(stop_rx.clone())).await {
            tracing::error!("background HTTP server stopped: {e}");
        }
    };
    #[cfg(feature = "zenoh")]
    let z = async {
        if let Some((session, _)) = &zenoh {
            let zstate = crate::zenoh::ZenohState::new(state.service().clone());
            if let Err(e) = crate::zenoh::serve(session, zstate, stopped(stop_rx.clone())).await {
                tracing::error!("background zenoh server stopped: {e}");
            }
            if let Err(e) = session.close().await {
                tracing::warn!("closing the zenoh session: {e}");
            }
        }
    };
    #[cfg(not(feature = "zenoh"))]
    let z = async {};
    tokio::join!(http, z);
    drop(opts);
}

impl Drop for BackgroundServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(true);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
