//! `--policy KIND[:PATH]`, parsed in one place for `eval` and `watch`, and
//! the loading of what it names.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use codimad_policies::eval::{Controller, MappoController, StudentController};
use codimad_policies::student::{FusedStudent, NoiseMode, NoiseSpec, StudentKind, StudentPolicy};
use codimad_sim::{EnvConfig, ScriptedTeam, TaskKind, TeamKind, TeamSpec};

/// The kinds `--policy` takes, for help and errors.
pub const POLICY_HELP: &str =
    "oracle, mappo-local, codimad, bc-rnn, codimad-no-rnn (KIND:PATH), scripted, random";

/// A policy as `--policy` names it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicySpec {
    /// A hand-written team of the simulation (`scripted`, `random`): it
    /// reads the simulation's state, so it runs in-process only.
    Team(TeamKind),
    /// A `train-mappo` checkpoint folder (`oracle:PATH`, `mappo-local:PATH`;
    /// the checkpoint says which actor it holds).
    Mappo(PathBuf),
    /// A `train-student` folder of the given kind.
    Student(StudentKind, PathBuf),
}

impl std::str::FromStr for PolicySpec {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        let (kind, path) = match s.split_once(':') {
            Some((k, p)) if !p.is_empty() => (k, Some(PathBuf::from(p))),
            Some((k, _)) => (k, None),
            None => (s, None),
        };
        Ok(match (kind, path) {
            ("scripted", None) => PolicySpec::Team(TeamKind::Scripted),
            ("random", None) => PolicySpec::Team(TeamKind::Random),
            ("scripted" | "random", Some(_)) => bail!("--policy {kind} takes no path"),
            ("oracle" | "mappo-local", Some(p)) => PolicySpec::Mappo(p),
            (k, Some(p)) => match k.parse::<StudentKind>() {
                Ok(sk) => PolicySpec::Student(sk, p),
                Err(_) => bail!("unknown policy kind `{k}` ({POLICY_HELP})"),
            },
            (k, None) => match k {
                "oracle" | "mappo-local" | "codimad" | "bc-rnn" | "codimad-no-rnn" => {
                    bail!("--policy {k} needs a path: {k}:PATH")
                }
                _ => bail!("unknown policy kind `{k}` ({POLICY_HELP})"),
            },
        })
    }
}

/// The scripted team's settings, parsed in one place for the subcommands
/// that can run it (`rollout`, `eval`, `record`).
#[derive(clap::Args, Clone, Copy, Debug)]
pub struct ScriptedArgs {
    /// The scripted team's clearance, in arena units: how far beyond
    /// contact it keeps from obstacles, walls and teammates over its
    /// look-ahead (docs/tasks.md, "The scripted team's clearance"; 0.5 is the
    /// team as written). Only with the scripted team.
    #[arg(long, default_value_t = ScriptedTeam::DEFAULT_CLEARANCE)]
    pub clearance: f32,
}

impl ScriptedArgs {
    /// The scripted team, or why the clearance is refused. `scripted` says
    /// whether the subcommand runs it: a clearance other than the default
    /// is refused where it does not, since it would change nothing.
    pub fn team(&self, scripted: bool) -> Result<ScriptedTeam> {
        let team = ScriptedTeam::new(self.clearance)?;
        anyhow::ensure!(
            scripted || team == ScriptedTeam::default(),
            "--clearance sets the scripted team's clearance; this run has no scripted team"
        );
        Ok(team)
    }

    /// `kind` with these settings.
    pub fn spec(&self, kind: TeamKind) -> Result<TeamSpec> {
        Ok(TeamSpec {
            kind,
            scripted: self.team(kind == TeamKind::Scripted)?,
        })
    }
}

/// A learned policy, loaded, with the task config it was trained on.
pub struct Loaded {
    /// The controller.
    pub controller: Box<dyn Controller>,
    /// Its task config (the student's, with its sensing radius).
    pub env: EnvConfig,
}

impl PolicySpec {
    /// Whether it names a diffusion student (one with sampling noise).
    pub fn is_diffusion(&self) -> bool {
        matches!(self, PolicySpec::Student(k, _) if k.diffusion())
    }

    /// Loads a learned policy, checking that it was trained on `task`;
    /// `seed` seeds a student's sampling noise. `None` for a team.
    pub fn load(&self, task: TaskKind, seed: u64) -> Result<Option<Loaded>> {
        self.load_as(task, seed, false, NoiseSpec::default())
    }

    /// [`PolicySpec::load`], with a student on the fused inference path
    /// ([`FusedStudent`]: what `codimad agent` runs) instead of candle's
    /// when `fused`, and a diffusion student drawing its noise by `noise`
    /// (when and at what scale).
    pub fn load_as(
        &self,
        task: TaskKind,
        seed: u64,
        fused: bool,
        noise: NoiseSpec,
    ) -> Result<Option<Loaded>> {
        let loaded = match self {
            PolicySpec::Team(_) => return Ok(None),
            PolicySpec::Mappo(p) => {
                let (c, env) =
                    MappoController::load(p).with_context(|| format!("loading {}", p.display()))?;
                Loaded {
                    controller: Box::new(c),
                    env,
                }
            }
            PolicySpec::Student(kind, p) if fused => {
                let pol = FusedStudent::load(p, seed)
                    .with_context(|| format!("loading {}", p.display()))?
                    .with_noise(noise);
                check_kind(p, pol.kind(), *kind)?;
                let env = pol.meta().env.clone();
                Loaded {
                    controller: Box::new(pol),
                    env,
                }
            }
            PolicySpec::Student(kind, p) => {
                let pol = StudentPolicy::load(p, seed)
                    .with_context(|| format!("loading {}", p.display()))?
                    .with_noise(noise);
                check_kind(p, pol.meta().kind, *kind)?;
                let env = pol.meta().env.clone();
                Loaded {
                    controller: Box::new(StudentController(pol)),
                    env,
                }
            }
        };
        anyhow::ensure!(
            loaded.env.kind() == task,
            "the policy was trained on `{}`, not `{task}`",
            loaded.env.kind()
        );
        Ok(Some(loaded))
    }
}

/// The noise `--student-noise` / `--noise-scale` ask for (`mode` at
/// `scale`), refused unless it is the paper's sampler or `policy` is a
/// diffusion student (`diffusion`).
pub(crate) fn student_noise(
    diffusion: bool,
    policy: &str,
    mode: NoiseMode,
    scale: f32,
) -> Result<NoiseSpec> {
    let noise = NoiseSpec::new(mode, scale).map_err(|e| anyhow::anyhow!("--noise-scale: {e}"))?;
    anyhow::ensure!(
        noise.is_default() || diffusion,
        "--student-noise and --noise-scale apply to diffusion students (codimad, codimad-no-rnn), not {policy}"
    );
    Ok(noise)
}

/// That the student in `dir` is of the kind `--policy` named.
pub(crate) fn check_kind(
    dir: &std::path::Path,
    found: StudentKind,
    named: StudentKind,
) -> Result<()> {
    anyhow::ensure!(
        found == named,
        "{} holds a {} student, not {}",
        dir.display(),
        found.name(),
        named.name()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policy_specs_parse() {
        let p = |s: &str| s.parse::<PolicySpec>();
        assert_eq!(p("scripted").unwrap(), PolicySpec::Team(TeamKind::Scripted));
        assert_eq!(p("random").unwrap(), PolicySpec::Team(TeamKind::Random));
        assert_eq!(
            p("oracle:ck/o").unwrap(),
            PolicySpec::Mappo(PathBuf::from("ck/o"))
        );
        assert_eq!(
            p("bc-rnn:ck/s").unwrap(),
            PolicySpec::Student(StudentKind::BcRnn, PathBuf::from("ck/s"))
        );
        for (bad, says) in [
            ("oracle", "needs a path"),
            ("codimad:", "needs a path"),
            ("scripted:x", "takes no path"),
            ("sarsa:x", "unknown policy kind"),
            ("sarsa", "unknown policy kind"),
        ] {
            let e = p(bad).unwrap_err().to_string();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }
}
