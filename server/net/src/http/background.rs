//! A server on `127.0.0.1:0` in a background thread with its own runtime,
//! stopped and joined on drop: for tests, examples and embedding the server
//! in a synchronous program (the `codimad` workers use it as the "embedded
//! server").

use std::net::SocketAddr;
use std::thread::JoinHandle;

use crate::http::{serve, AppState};
use crate::{Limits, Service};

/// A running loopback server; dropping it shuts it down and joins its thread.
pub struct BackgroundServer {
    /// The bound address (`127.0.0.1:PORT`).
    pub addr: SocketAddr,
    /// The service behind it (to inspect sessions).
    pub service: Service,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl BackgroundServer {
    /// Starts a server on a free loopback port with `limits` and an optional token.
    pub fn spawn(limits: Limits, token: Option<&str>) -> std::io::Result<Self> {
        let service = Service::new(limits);
        let state = AppState::new(service.clone()).with_token(token.map(str::to_string));
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let (addr_tx, addr_rx) = std::sync::mpsc::channel::<std::io::Result<SocketAddr>>();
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
            rt.block_on(async move {
                let listener = match tokio::net::TcpListener::bind("127.0.0.1:0").await {
                    Ok(l) => l,
                    Err(e) => {
                        let _ = addr_tx.send(Err(e));
                        return;
                    }
                };
                let _ = addr_tx.send(listener.local_addr());
                if let Err(e) = serve(listener, state, async {
                    let _ = stop_rx.await;
                })
                .await
                {
                    tracing::error!("background server stopped: {e}");
                }
            });
        });
        let addr = addr_rx
            .recv()
            .map_err(|_| std::io::Error::other("server thread exited before binding"))??;
        Ok(Self {
            addr,
            service,
            stop: Some(stop_tx),
            thread: Some(thread),
        })
    }

    /// The base URL, `http://127.0.0.1:PORT`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for BackgroundServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
