//! `codimad serve`: the environment server over HTTP, until SIGINT/SIGTERM.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, Result};
use codimad_server::http::{serve, AppState};
use codimad_server::{Limits, Service};

/// Flags of `codimad serve`.
#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// Address to listen on. Loopback by default: anything else exposes the
    /// simulation to the network (use --token then).
    #[arg(long, default_value = "127.0.0.1:8765")]
    http: SocketAddr,
    /// Require `Authorization: Bearer <T>` on every route but /healthz.
    #[arg(long)]
    token: Option<String>,
    /// Most envs in one batch.
    #[arg(long, default_value_t = Limits::default().max_envs_per_batch)]
    max_envs: usize,
    /// Most sessions at once.
    #[arg(long, default_value_t = Limits::default().max_sessions)]
    max_sessions: usize,
    /// Largest request body in bytes.
    #[arg(long, default_value_t = Limits::default().max_body_bytes)]
    max_body_bytes: usize,
    /// Seconds without a request after which a session is closed.
    #[arg(long, default_value_t = Limits::default().idle_ttl.as_secs())]
    idle_ttl_s: u64,
    /// Seconds after which a request fails with `timeout`.
    #[arg(long, default_value_t = Limits::default().request_timeout.as_secs())]
    request_timeout_s: u64,
}

/// Resolves on the first SIGINT or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!("cannot listen for SIGINT: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
    tracing::info!("shutting down: finishing in-flight requests");
}

/// Runs the server.
pub fn run(a: ServeArgs) -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    if !a.http.ip().is_loopback() {
        tracing::warn!(
            addr = %a.http,
            "listening on a non-loopback address: the server is reachable from the network{}",
            if a.token.is_none() { " and has no --token" } else { "" }
        );
    }
    let limits = Limits {
        max_envs_per_batch: a.max_envs,
        max_sessions: a.max_sessions,
        max_body_bytes: a.max_body_bytes,
        idle_ttl: Duration::from_secs(a.idle_ttl_s),
        request_timeout: Duration::from_secs(a.request_timeout_s),
    };
    let service = Service::new(limits);
    let server_id = service.server_id().to_string();
    let state = AppState::new(service).with_token(a.token);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the tokio runtime")?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(a.http)
            .await
            .with_context(|| format!("cannot listen on {}", a.http))?;
        let addr = listener.local_addr()?;
        tracing::info!(%addr, server_id, "codimad server listening");
        // One line on stdout for scripts that pass port 0.
        println!("listening on http://{addr}");
        serve(listener, state, shutdown_signal())
            .await
            .context("server failed")
    })?;
    tracing::info!("stopped");
    Ok(())
}
