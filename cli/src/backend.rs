//! Where a worker's environments run: in this process, on the embedded
//! server (a loopback HTTP server inside this process), on a server over
//! HTTP, or on a server of a zenoh network. The workers see only a
//! `WorkerEnv` over a `codimad-client` batch, so they run unchanged on each.

use std::time::Duration;

use anyhow::{bail, Context, Result};
use codimad_client::{EnvBatch, Format, HttpClient, ZenohClient};
use codimad_policies::envs::{local_env, ClientEnv, WorkerEnv};
use codimad_server::http::BackgroundServer;
use codimad_server::zenoh::NetConfig;
use codimad_server::{CreateBatch, Limits};
use codimad_sim::{AutoresetMode, EnvConfig, ViewSet};

/// Where a worker's environments run, as `--server` names it (parsed here,
/// for every subcommand that takes the option).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ServerSpec {
    /// `in-process`: a `VecEnv` in this process.
    InProcess,
    /// `embedded`: a loopback HTTP server inside this process.
    Embedded,
    /// `http://HOST:PORT`: a server over HTTP.
    Http(String),
    /// `zenoh:tcp/HOST:PORT[?server=ID]`: a server of a zenoh network (the
    /// ID may be left out when the network has one server).
    Zenoh {
        /// The endpoint to connect to.
        endpoint: String,
        /// The server id, if given.
        server_id: Option<String>,
    },
}

/// The values `--server` takes, for help and errors.
pub const SERVER_HELP: &str =
    "in-process, embedded, http://HOST:PORT or zenoh:tcp/HOST:PORT[?server=ID]";

impl std::str::FromStr for ServerSpec {
    type Err = anyhow::Error;

    fn from_str(spec: &str) -> Result<Self> {
        Ok(match spec {
            "in-process" => ServerSpec::InProcess,
            "embedded" => ServerSpec::Embedded,
            url if url.starts_with("http://") => ServerSpec::Http(url.to_string()),
            z if z.starts_with("zenoh:") => {
                let rest = &z["zenoh:".len()..];
                let (endpoint, server_id) = match rest.split_once("?server=") {
                    Some((e, id)) => (e, Some(id.to_string())),
                    None => (rest, None),
                };
                anyhow::ensure!(
                    endpoint.starts_with("tcp/"),
                    "`{spec}`: the zenoh endpoint must be tcp/HOST:PORT"
                );
                ServerSpec::Zenoh {
                    endpoint: endpoint.to_string(),
                    server_id,
                }
            }
            o => bail!("`{o}`: use {SERVER_HELP}"),
        })
    }
}

impl ServerSpec {
    /// Whether the environments run in this process (no server at all).
    pub fn is_in_process(&self) -> bool {
        *self == ServerSpec::InProcess
    }
}

/// A place to create batches.
pub enum Backend {
    /// `VecEnv` in this process.
    InProcess,
    /// A server over HTTP (the embedded one is kept alive here).
    Http(HttpClient, Option<BackgroundServer>),
    /// A server on a zenoh network.
    Zenoh(ZenohClient),
}

/// A batch a [`Backend`] made, with the server session holding it.
pub struct Opened {
    /// The batch, as the workers see it.
    pub env: Box<WorkerEnv<'static>>,
    /// The session id on the server (`None` in-process).
    pub session_id: Option<String>,
}

impl Backend {
    /// Connects to (or starts) what `spec` names; `token` is sent to a
    /// server that requires one.
    pub fn new(spec: &ServerSpec, token: Option<String>) -> Result<Self> {
        Ok(match spec {
            ServerSpec::InProcess => Backend::InProcess,
            ServerSpec::Embedded => {
                let server = BackgroundServer::spawn(
                    Limits {
                        max_envs_per_batch: 4096,
                        ..Limits::default()
                    },
                    None,
                )
                .context("cannot start the embedded server")?;
                Backend::Http(HttpClient::new(&server.url()), Some(server))
            }
            ServerSpec::Http(url) => {
                let c = HttpClient::new(url).with_token(token);
                c.info()
                    .with_context(|| format!("the server at {url} does not answer"))?;
                Backend::Http(c, None)
            }
            ServerSpec::Zenoh {
                endpoint,
                server_id,
            } => Backend::Zenoh(zenoh_client(endpoint, server_id.as_deref(), token)?),
        })
    }

    /// For progress lines.
    pub fn describe(&self) -> String {
        match self {
            Backend::InProcess => "in-process batches".into(),
            Backend::Http(_, Some(s)) => format!("embedded server {}", s.url()),
            Backend::Http(c, None) => format!("server {c:?}"),
            Backend::Zenoh(c) => format!("zenoh server {}", c.server_id()),
        }
    }

    /// A SameStep batch of `m` envs of `cfg` (seeds `seed + i`) rendering `views`.
    pub fn env(
        &self,
        cfg: &EnvConfig,
        m: usize,
        seed: u64,
        views: ViewSet,
    ) -> Result<Box<WorkerEnv<'static>>> {
        Ok(self.open(cfg, m, seed, views)?.env)
    }

    /// [`Backend::env`], with the session id of the server holding it.
    pub fn open(&self, cfg: &EnvConfig, m: usize, seed: u64, views: ViewSet) -> Result<Opened> {
        let req = || -> Result<CreateBatch> {
            Ok(CreateBatch {
                task: cfg.kind().name().into(),
                config: serde_json::to_value(cfg)?,
                num_envs: m,
                n_robots: None,
                seed,
                views: views.iter().collect(),
                autoreset: AutoresetMode::SameStep,
                obs_encoding: Default::default(),
            })
        };
        fn wrap<B: EnvBatch + 'static>(b: B, cfg: &EnvConfig) -> Result<Opened> {
            anyhow::ensure!(
                b.spec().config == *cfg,
                "the server built another config than asked for"
            );
            let session_id = Some(b.spec().session_id.clone());
            Ok(Opened {
                env: Box::new(ClientEnv::new(b)?),
                session_id,
            })
        }
        match self {
            Backend::InProcess => Ok(Opened {
                env: Box::new(local_env(cfg.clone(), m, seed, views)?),
                session_id: None,
            }),
            Backend::Http(c, _) => wrap(c.create(&req()?, Format::Safetensors)?, cfg),
            Backend::Zenoh(c) => wrap(c.create(&req()?, Format::Safetensors)?, cfg),
        }
    }
}

/// A client of the zenoh server `server_id` (or of the only server there)
/// at `endpoint`.
fn zenoh_client(
    endpoint: &str,
    server_id: Option<&str>,
    token: Option<String>,
) -> Result<ZenohClient> {
    let net = NetConfig::client(&[endpoint]);
    zenoh_client_on(&net, endpoint, server_id, token, Duration::from_secs(10))
}

/// A client of server `server_id` (discovered when there is one) on a
/// session opened with `net` (credentials, allow-remote), joined at
/// `endpoint`, waiting up to `wait` for the server's route.
pub fn zenoh_client_on(
    net: &NetConfig,
    endpoint: &str,
    server_id: Option<&str>,
    token: Option<String>,
    wait: Duration,
) -> Result<ZenohClient> {
    let session = codimad_client::open_session(net)
        .with_context(|| format!("cannot join the zenoh network at {endpoint}"))?;
    let id = match server_id {
        Some(id) => id.to_string(),
        None => {
            let mut found = Vec::new();
            for _ in 0..20 {
                found = codimad_client::discover(
                    &session,
                    token.as_deref(),
                    Duration::from_millis(500),
                )?;
                if !found.is_empty() {
                    break;
                }
            }
            match found.as_slice() {
                [one] => one.server_id.clone(),
                [] => bail!("no codimad server answers on the zenoh network at {endpoint}"),
                many => bail!(
                    "several servers on {endpoint}: pick one with ?server=ID ({})",
                    many.iter()
                        .map(|s| s.server_id.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            }
        }
    };
    Ok(ZenohClient::connect(session, &id, token, wait)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn server_specs_parse() {
        let p = |s: &str| s.parse::<ServerSpec>();
        assert_eq!(p("in-process").unwrap(), ServerSpec::InProcess);
        assert_eq!(p("embedded").unwrap(), ServerSpec::Embedded);
        assert_eq!(
            p("http://127.0.0.1:8765").unwrap(),
            ServerSpec::Http("http://127.0.0.1:8765".into())
        );
        assert_eq!(
            p("zenoh:tcp/127.0.0.1:7447?server=lab").unwrap(),
            ServerSpec::Zenoh {
                endpoint: "tcp/127.0.0.1:7447".into(),
                server_id: Some("lab".into())
            }
        );
        assert_eq!(
            p("zenoh:tcp/127.0.0.1:7447").unwrap(),
            ServerSpec::Zenoh {
                endpoint: "tcp/127.0.0.1:7447".into(),
                server_id: None
            }
        );
        for bad in [
            "",
            "local",
            "https://x",
            "zenoh:udp/127.0.0.1:1",
            "HTTP://x",
        ] {
            assert!(p(bad).is_err(), "{bad}");
        }
    }
}
