//! `codimad golden`: a seeded action sequence run in-process and written to
//! a safetensors file, the reference other clients must reproduce.
//!
//! The Python client's tests replay the recorded actions over HTTP and
//! assert that every observation, reward, flag and per-episode info is
//! bitwise equal. The batch is built from the same `CreateBatch` request a
//! server takes, so both sides go through one config path.
//!
//! File layout (T steps, M envs, N robots; every tensor C-order):
//! - `actions` F32 `[T, M, N, 2]`: uniform in ±1.2 `max_speed` (so norm
//!   clipping is exercised), drawn from a splitmix64 stream seeded by `--seed`.
//! - `reset_<view>` F32 `[M, ...]`: observations after `reset(seeds = seed + i)`.
//! - `<view>` F32 `[T, M, ...]`: observations after each step.
//! - `reward` F32, `terminated`/`truncated`/`final_mask`/`final_success`/
//!   `final_terminated` U8, `collisions`/`final_collisions`/`final_length`
//!   U32, `final_metric`/`final_return` F32, all `[T, M]`.
//! - `final_<view>` F32 `[T, M, ...]` (`same_step` only): the step's final
//!   observations, zero where the server sends none.
//! - `__metadata__`: the create request as JSON (`request`), and T.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use codimad_server::{codec, CreateBatch, StepOutput};
use codimad_sim::{AutoresetMode, TaskKind, VecEnv, View};

/// Flags of `codimad golden`.
#[derive(clap::Args, Debug)]
pub struct GoldenArgs {
    /// coverage, pursuit or box.
    #[arg(long)]
    task: TaskKind,
    /// Creation seed (env `i` resets with `seed + i`) and action stream seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Batch steps to record.
    #[arg(long, default_value_t = 50)]
    steps: usize,
    /// Output file (safetensors).
    #[arg(long)]
    out: PathBuf,
    /// M, envs in the batch.
    #[arg(long, default_value_t = 2)]
    envs: usize,
    /// Team size N (default: the task config's, 3).
    #[arg(long)]
    n_robots: Option<usize>,
    /// Views to record, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "oracle_local,oracle_global,student,state"
    )]
    views: Vec<View>,
    /// next_step, same_step or disabled (disabled stops recording at the
    /// first ended episode).
    #[arg(long, default_value = "same_step")]
    autoreset: AutoresetMode,
    /// Task config overrides as JSON, e.g. '{"common": {"horizon": 20}}'.
    #[arg(long)]
    config: Option<String>,
}

/// splitmix64: a tiny, fully specified generator, so the action stream does
/// not depend on any crate's RNG. The actions are stored in the file anyway.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        codimad_sim::rng::splitmix64(&mut self.0)
    }

    /// Uniform in [-1, 1).
    fn symmetric(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// One growing tensor of the file.
struct Record {
    dtype: &'static str,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

#[derive(Default)]
struct Recorder {
    tensors: BTreeMap<String, Record>,
}

impl Recorder {
    fn push(&mut self, name: &str, dtype: &'static str, row_shape: &[usize], bytes: Vec<u8>) {
        let r = self
            .tensors
            .entry(name.to_string())
            .or_insert_with(|| Record {
                dtype,
                shape: std::iter::once(0)
                    .chain(row_shape.iter().copied())
                    .collect(),
                bytes: Vec::new(),
            });
        r.shape[0] += 1;
        r.bytes.extend(bytes);
    }

    fn set(&mut self, name: &str, dtype: &'static str, shape: Vec<usize>, bytes: Vec<u8>) {
        self.tensors.insert(
            name.to_string(),
            Record {
                dtype,
                shape,
                bytes,
            },
        );
    }

    /// The safetensors format: u64 LE header length, JSON header, raw data.
    fn write(&self, metadata: BTreeMap<String, String>, path: &PathBuf) -> Result<()> {
        let mut header = serde_json::Map::new();
        header.insert("__metadata__".into(), serde_json::to_value(metadata)?);
        let mut offset = 0usize;
        for (name, r) in &self.tensors {
            header.insert(
                name.clone(),
                serde_json::json!({
                    "dtype": r.dtype,
                    "shape": r.shape,
                    "data_offsets": [offset, offset + r.bytes.len()],
                }),
            );
            offset += r.bytes.len();
        }
        let mut h = serde_json::to_vec(&serde_json::Value::Object(header))?;
        // Pad so the data starts 8-byte aligned, as the reference writer does.
        while (h.len() + 8) % 8 != 0 {
            h.push(b' ');
        }
        let mut out = Vec::with_capacity(8 + h.len() + offset);
        out.extend((h.len() as u64).to_le_bytes());
        out.extend(h);
        for r in self.tensors.values() {
            out.extend(&r.bytes);
        }
        std::fs::write(path, out).with_context(|| format!("cannot write {}", path.display()))
    }
}

fn f32_bytes(x: &[f32]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn u32_bytes(x: &[u32]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn flag_bytes(x: impl Iterator<Item = bool>) -> Vec<u8> {
    x.map(u8::from).collect()
}

fn record_step(rec: &mut Recorder, env: &VecEnv, out: &StepOutput) {
    let m = env.num_envs();
    for (view, t) in &out.obs.views {
        rec.push(view.name(), "F32", &t.shape, f32_bytes(&t.data));
    }
    if env.config().autoreset == AutoresetMode::SameStep {
        for (view, t) in &out.obs.views {
            let data = match out.final_obs.get(*view) {
                Some(f) => f.data.clone(),
                None => vec![0.0; t.data.len()],
            };
            rec.push(
                &format!("final_{}", view.name()),
                "F32",
                &t.shape,
                f32_bytes(&data),
            );
        }
    }
    rec.push("reward", "F32", &[m], f32_bytes(&out.reward));
    rec.push(
        "terminated",
        "U8",
        &[m],
        flag_bytes(out.terminated.iter().copied()),
    );
    rec.push(
        "truncated",
        "U8",
        &[m],
        flag_bytes(out.truncated.iter().copied()),
    );
    rec.push("collisions", "U32", &[m], u32_bytes(&out.collisions));
    let info = &out.final_info;
    let col = |f: &dyn Fn(&codimad_sim::EpisodeInfo) -> f32| -> Vec<f32> {
        info.iter().map(|i| i.as_ref().map_or(0.0, f)).collect()
    };
    let colu = |f: &dyn Fn(&codimad_sim::EpisodeInfo) -> u32| -> Vec<u32> {
        info.iter().map(|i| i.as_ref().map_or(0, f)).collect()
    };
    let colb = |f: &dyn Fn(&codimad_sim::EpisodeInfo) -> bool| -> Vec<u8> {
        flag_bytes(info.iter().map(|i| i.as_ref().is_some_and(f)))
    };
    rec.push("final_mask", "U8", &[m], colb(&|_| true));
    rec.push("final_metric", "F32", &[m], f32_bytes(&col(&|i| i.metric)));
    rec.push("final_success", "U8", &[m], colb(&|i| i.success));
    rec.push(
        "final_collisions",
        "U32",
        &[m],
        u32_bytes(&colu(&|i| i.collisions)),
    );
    rec.push("final_length", "U32", &[m], u32_bytes(&colu(&|i| i.length)));
    rec.push(
        "final_return",
        "F32",
        &[m],
        f32_bytes(&col(&|i| i.episode_return)),
    );
    rec.push("final_terminated", "U8", &[m], colb(&|i| i.terminated));
}

/// Runs `codimad golden`.
pub fn run(a: GoldenArgs) -> Result<()> {
    let config = match &a.config {
        Some(s) => serde_json::from_str(s).context("--config is not JSON")?,
        None => serde_json::Value::Null,
    };
    let req = CreateBatch {
        task: a.task.name().to_string(),
        config,
        num_envs: a.envs,
        n_robots: a.n_robots,
        seed: a.seed,
        views: a.views.clone(),
        autoreset: a.autoreset,
        obs_encoding: Default::default(),
    };
    let mut env = VecEnv::new(req.batch_config()?)?;
    let (m, n) = (env.num_envs(), env.n_robots());
    let max_speed = env.config().env.common.max_speed;
    let seeds: Vec<u64> = (0..m as u64).map(|i| a.seed + i).collect();
    env.reset(Some(&seeds), None)?;

    let mut rec = Recorder::default();
    for (view, t) in codec::observation(&env).views {
        rec.set(
            &format!("reset_{}", view.name()),
            "F32",
            t.shape,
            f32_bytes(&t.data),
        );
    }
    let mut rng = SplitMix64(a.seed ^ 0x636F_6469_6D61_6400);
    let mut steps = 0;
    for _ in 0..a.steps {
        let actions: Vec<f32> = (0..m * n * 2)
            .map(|_| 1.2 * max_speed * rng.symmetric())
            .collect();
        env.step(&actions)?;
        let out = codec::step_output(&env);
        rec.push("actions", "F32", &[m, n, 2], f32_bytes(&actions));
        record_step(&mut rec, &env, &out);
        steps += 1;
        if a.autoreset == AutoresetMode::Disabled && out.final_info.iter().any(Option::is_some) {
            break;
        }
    }
    let mut meta = BTreeMap::new();
    meta.insert("request".to_string(), serde_json::to_string(&req)?);
    meta.insert("steps".to_string(), steps.to_string());
    rec.write(meta, &a.out)?;
    println!(
        "wrote {} steps of {} (M={m}, N={n}, seed {}) to {}",
        steps,
        a.task,
        a.seed,
        a.out.display()
    );
    Ok(())
}
