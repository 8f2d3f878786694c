//! `codimad serve`: the environment server over HTTP and, with `--zenoh`,
//! zenoh, until SIGINT/SIGTERM.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, Result};
use codimad_server::http::{serve, AppState};
use codimad_server::zenoh::{NetConfig, ZenohState};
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
    /// Also serve over zenoh, listening on this endpoint (repeatable), e.g.
    /// `tcp/127.0.0.1:7447`; port 0 picks a free port.
    #[arg(long, value_name = "ENDPOINT")]
    zenoh: Vec<String>,
    /// Zenoh endpoints to connect to (repeatable): another server or a
    /// router, to join one zenoh network (see docs/scaling.md).
    #[arg(long, value_name = "ENDPOINT")]
    zenoh_connect: Vec<String>,
    /// Zenoh mode of this server: peer, router or client.
    #[arg(long, default_value = "peer")]
    zenoh_mode: codimad_server::zenoh::ZenohMode,
    /// This server's id, the `<server-id>` of its zenoh keys
    /// `codimad/<server-id>/...` (random when not given).
    #[arg(long)]
    server_id: Option<String>,
    /// Accept zenoh endpoints that are not loopback addresses.
    #[arg(long)]
    allow_remote: bool,
    /// zenoh access control: a JSON file of zenoh's `access_control`
    /// section (docs/deploy/access-control.json holds each robot-I/O agent
    /// to its own robot's keys). Needs --zenoh-users.
    #[arg(long, value_name = "FILE", requires = "zenoh_users")]
    zenoh_access_control: Option<std::path::PathBuf>,
    /// A `user:password` file (one per line): every zenoh session that
    /// connects must authenticate as one of them (docs/deploy.md).
    #[arg(long, value_name = "FILE")]
    zenoh_users: Option<std::path::PathBuf>,
    /// Folder of replay files (`--save-episodes` of eval and record) that
    /// the viewer at `/` lists and plays (docs/viewer.md).
    #[arg(long, value_name = "DIR")]
    replays: Option<std::path::PathBuf>,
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
/// The service `a` describes: its limits, id and token.
fn service(a: &ServeArgs) -> Result<Service> {
    let limits = Limits {
        max_envs_per_batch: a.max_envs,
        max_sessions: a.max_sessions,
        max_body_bytes: a.max_body_bytes,
        idle_ttl: Duration::from_secs(a.idle_ttl_s),
        request_timeout: Duration::from_secs(a.request_timeout_s),
    };
    let service = match &a.server_id {
        Some(id) => {
            codimad_server::zenoh::check_server_id(id)?;
            Service::with_server_id(limits, id.clone())
        }
        None => Service::new(limits),
    };
    Ok(service.with_token(a.token.clone()))
}

/// The `access_control` section in `path` (JSON; zenoh checks its rules).
fn read_access_control(path: &std::path::Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading --zenoh-access-control {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    anyhow::ensure!(
        v.is_object() && v.get("rules").is_some(),
        "{} is not an access_control section (an object with `rules`, `subjects`, `policies`)",
        path.display()
    );
    Ok(v)
}

/// Runs `codimad serve` until Ctrl-C.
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
    let service = service(&a)?;
    let server_id = service.server_id().to_string();
    let zenoh_net = (!a.zenoh.is_empty() || !a.zenoh_connect.is_empty()).then(|| NetConfig {
        mode: a.zenoh_mode,
        listen: a.zenoh.clone(),
        connect: a.zenoh_connect.clone(),
        multicast_scouting: false,
        allow_remote: a.allow_remote,
        users_file: a.zenoh_users.clone(),
        ..NetConfig::default()
    });
    anyhow::ensure!(
        a.zenoh_users.is_none() || zenoh_net.is_some(),
        "--zenoh-users needs --zenoh or --zenoh-connect"
    );
    let zenoh_net = match (zenoh_net, &a.zenoh_access_control) {
        (Some(mut net), Some(path)) => {
            net.access_control = Some(read_access_control(path)?);
            Some(net)
        }
        (None, Some(_)) => anyhow::bail!("--zenoh-access-control needs --zenoh or --zenoh-connect"),
        (net, None) => net,
    };
    if let Some(net) = &zenoh_net {
        // Fail before binding anything.
        net.to_zenoh().map_err(anyhow::Error::msg)?;
        for e in net.listen.iter().chain(&net.connect) {
            if !codimad_server::zenoh::is_loopback_endpoint(e) {
                tracing::warn!(endpoint = %e, "zenoh endpoint off loopback: the server is reachable from the network{}",
                    if a.token.is_none() { " and has no --token" } else { "" });
            }
        }
    }
    if let Some(dir) = &a.replays {
        anyhow::ensure!(dir.is_dir(), "--replays {} is not a folder", dir.display());
    }
    let state = AppState::new(service.clone()).with_replays(a.replays.clone());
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
        let zenoh = match &zenoh_net {
            Some(net) => Some(
                codimad_server::zenoh::open(net)
                    .await
                    .map_err(anyhow::Error::msg)?,
            ),
            None => None,
        };
        // One line per transport on stdout, for scripts that pass port 0.
        println!("listening on http://{addr}");
        if let Some((_, endpoint)) = &zenoh {
            println!(
                "zenoh server {server_id} on {}",
                endpoint.as_deref().unwrap_or("(no listener)")
            );
        }
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|s| *s).await;
        };
        tokio::spawn(async move {
            shutdown_signal().await;
            let _ = stop_tx.send(true);
        });
        let http = serve(listener, state, stopped(stop_rx.clone()));
        let z = async {
            if let Some((session, _)) = &zenoh {
                let zstate = ZenohState::new(service.clone());
                codimad_server::zenoh::serve(session, zstate, stopped(stop_rx.clone()))
                    .await
                    .map_err(|e| anyhow::anyhow!("zenoh server failed: {e}"))?;
                session
                    .close()
                    .await
                    .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
            }
            anyhow::Ok(())
        };
        let (h, z) = tokio::join!(http, z);
        h.context("server failed")?;
        z
    })?;
    tracing::info!("stopped");
    Ok(())
}
