//! Where a worker's environments run: in this process, on the embedded
//! server (a loopback HTTP server inside this process), on a server over
//! HTTP, or on a server of a zenoh network. The workers see only
//! `TrainEnv`, so they run unchanged on each.

use std::time::Duration;

use anyhow::{bail, Context, Result};
use codimad_client::{EnvBatch, Format, HttpClient, ZenohClient};
use codimad_policies::envs::{ClientEnv, LocalEnv, TrainEnv};
use codimad_server::http::BackgroundServer;
use codimad_server::zenoh::NetConfig;
use codimad_server::{CreateBatch, Limits};
use codimad_sim::{AutoresetMode, EnvConfig, ViewSet};

/// A place to create batches.
pub enum Backend {
    /// `VecEnv` in this process.
    InProcess,
    /// A server over HTTP (the embedded one is kept alive here).
    Http(HttpClient, Option<BackgroundServer>),
    /// A server on a zenoh network.
    Zenoh(ZenohClient),
}

impl Backend {
    /// `in-process`, `embedded`, `http://HOST:PORT` or
    /// `zenoh:tcp/HOST:PORT[?server=ID]` (ID may be left out when the
    /// network has one server).
    pub fn new(spec: &str) -> Result<Self> {
        Ok(match spec {
            "in-process" => Backend::InProcess,
            "embedded" => {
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
            url if url.starts_with("http://") => {
                let c = HttpClient::new(url);
                c.info()
                    .with_context(|| format!("the server at {url} does not answer"))?;
                Backend::Http(c, None)
            }
            z if z.starts_with("zenoh:") => {
                let rest = &z["zenoh:".len()..];
                let (endpoint, id) = match rest.split_once("?server=") {
                    Some((e, id)) => (e, Some(id)),
                    None => (rest, None),
                };
                let net = NetConfig::client(&[endpoint]);
                let session = codimad_client::open_session(&net)
                    .with_context(|| format!("cannot join the zenoh network at {endpoint}"))?;
                let id = match id {
                    Some(id) => id.to_string(),
                    None => {
                        let mut found = Vec::new();
                        for _ in 0..20 {
                            found = codimad_client::discover(&session, None, Duration::from_millis(500))?;
                            if !found.is_empty() {
                                break;
                            }
                        }
                        match found.as_slice() {
                            [one] => one.server_id.clone(),
                            [] => bail!("no codimad server answers on the zenoh network at {endpoint}"),
                            many => bail!(
                                "several servers on {endpoint}: pick one with ?server=ID ({})",
                                many.iter().map(|s| s.server_id.as_str()).collect::<Vec<_>>().join(", ")
                            ),
                        }
                    }
                };
                Backend::Zenoh(ZenohClient::connect(session, &id, None, Duration::from_secs(10))?)
            }
            o => bail!("`{o}`: use in-process, embedded, http://HOST:PORT or zenoh:tcp/HOST:PORT[?server=ID]"),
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
    ) -> Result<Box<dyn TrainEnv>> {
        let req = || -> Result<CreateBatch> {
            Ok(CreateBatch {
                task: cfg.kind().name().into(),
                config: serde_json::to_value(cfg)?,
                num_envs: m,
                n_robots: None,
                seed,
                views: views.iter().collect(),
                autoreset: AutoresetMode::SameStep,
            })
        };
        fn wrap<B: EnvBatch + 'static>(b: B, cfg: &EnvConfig) -> Result<Box<dyn TrainEnv>> {
            anyhow::ensure!(
                b.spec().config == *cfg,
                "the server built another config than asked for"
            );
            Ok(Box::new(ClientEnv::new(b)?))
        }
        match self {
            Backend::InProcess => Ok(Box::new(LocalEnv::new(cfg.clone(), m, seed, views)?)),
            Backend::Http(c, _) => wrap(c.create(&req()?, Format::Safetensors)?, cfg),
            Backend::Zenoh(c) => wrap(c.create(&req()?, Format::Safetensors)?, cfg),
        }
    }
}
