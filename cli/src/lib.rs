//! The `codimad` command line as a library: one module per subcommand,
//! each with its flags (`...Args`, clap) and its `run`; the binary
//! (`src/main.rs`) only parses the command line and dispatches. Tests call
//! the modules directly, e.g. [`pipeline::Pipeline`] without the CLI.
//!
//! # Layout
//! - [`pipeline`]: the whole paper flow (stages, budgets, typed results).
//! - [`train`], [`record`], [`train_student`], [`eval`]: one stage each.
//! - [`serve`], [`watch`], [`rollout`], [`golden`]: the server and its uses.
//! - [`agent`], [`deploy`]: one process per robot over zenoh (robot-I/O
//!   sessions), and the launcher of a whole deployment.
//! - [`bench`](mod@bench): the benchmarks, with [`link`], the shaped loopback link of
//!   `bench transport --link`; [`plot`], [`figures`], [`images`]: figures,
//!   all drawn by [`chart`] (plotters, PNG or SVG).
//! - [`backend`]: `--server`, parsed once. Private: `policy` (`--policy`) and the transport
//!   benchmark.

pub mod agent;
pub mod backend;
pub mod bench;
mod bench_transport;
pub mod chart;
pub mod deploy;
pub mod eval;
pub mod figures;
pub mod golden;
pub mod images;
pub mod link;
pub mod pipeline;
pub mod plot;
mod policy;
pub mod record;
mod replay;
pub mod rollout;
pub mod serve;
pub mod train;
pub mod train_student;
pub mod watch;

use anyhow::Result;

/// Parses a task config override given on the command line as JSON.
pub fn env_config(
    task: codimad_sim::TaskKind,
    n_robots: Option<usize>,
    config: Option<&str>,
) -> Result<codimad_sim::EnvConfig> {
    env_config_on(&codimad_sim::EnvConfig::new(task), n_robots, config)
}

/// [`env_config`] on `base` instead of the task's defaults (a resumed run's
/// checkpoint config).
pub fn env_config_on(
    base: &codimad_sim::EnvConfig,
    n_robots: Option<usize>,
    config: Option<&str>,
) -> Result<codimad_sim::EnvConfig> {
    let mut overrides: serde_json::Value = match config {
        Some(s) => {
            serde_json::from_str(s).map_err(|e| anyhow::anyhow!("--config is not JSON: {e}"))?
        }
        None => serde_json::json!({}),
    };
    if let Some(n) = n_robots {
        overrides["common"]["n_robots"] = serde_json::json!(n);
    }
    Ok(base.merged(&overrides)?)
}

/// Overrides top-level fields of `cfg` with a JSON object from the flag
/// `flag`; unknown fields are errors (configs with `deny_unknown_fields`
/// would reject them anyway, this names the flag).
pub fn patch_config<T: serde::Serialize + serde::de::DeserializeOwned>(
    cfg: T,
    json: &str,
    flag: &str,
) -> Result<T> {
    use anyhow::Context;
    let patch: serde_json::Value =
        serde_json::from_str(json).with_context(|| format!("{flag} is not JSON"))?;
    let mut base = serde_json::to_value(&cfg)?;
    for (k, v) in patch
        .as_object()
        .with_context(|| format!("{flag} must be a JSON object"))?
    {
        anyhow::ensure!(base.get(k).is_some(), "unknown field `{k}` in {flag}");
        base[k] = v.clone();
    }
    Ok(serde_json::from_value(base)?)
}
