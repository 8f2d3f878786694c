//! `codimad pipeline` end to end on pursuit with the shipped oracle and tiny
//! budgets: every stage runs, results.json has every policy, the figures are
//! written, a second run skips every stage, and a changed budget redoes only
//! the stages that depend on it.

use std::path::Path;
use std::process::Command;

use codimad::pipeline::{Budget, Method, Pipeline, Preset};
use codimad_sim::TaskKind;

fn pipeline(out: &Path, budget: &str) -> String {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_codimad"))
        .args([
            "pipeline", "--task", "pursuit", "--preset", "demo", "--oracle",
        ])
        .arg(repo.join("checkpoints/pursuit/oracle"))
        .arg("--budget")
        .arg(budget)
        .arg("--out")
        .arg(out)
        .output()
        .expect("run codimad pipeline");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "pipeline failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    stdout
}

#[test]
fn pipeline_runs_every_stage_and_resumes() {
    let dir = std::env::temp_dir().join(format!("codimad-pipeline-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let budget = r#"{"local_steps": 1600, "record_episodes": 16, "min_kept": 3, "student_epochs": 1, "eval_episodes": 4}"#;
    let first = pipeline(&dir, budget);
    for stage in [
        "MAPPO-Local",
        "dataset",
        "student codimad-s0",
        "student bc-rnn-s0",
        "student codimad-no-rnn-s0",
        "evaluation",
    ] {
        assert!(
            first
                .lines()
                .any(|l| l.contains(stage) && l.contains("done in")),
            "{stage} did not run:\n{first}"
        );
    }
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("results.json")).unwrap()).unwrap();
    let pursuit = &results["results"]["pursuit"];
    for p in [
        "oracle",
        "mappo-local",
        "codimad",
        "bc-rnn",
        "codimad-no-rnn",
    ] {
        let m = pursuit[p]["metric_mean"].as_f64().unwrap_or(-1.0);
        assert!((0.0..=100.0).contains(&m), "{p}: {m}");
        assert_eq!(pursuit[p]["episodes"], 4, "{p}");
    }
    // The shipped oracle captures nearly always, even in 4 episodes.
    assert!(pursuit["oracle"]["metric_mean"].as_f64().unwrap() >= 50.0);
    let md = std::fs::read_to_string(dir.join("results.md")).unwrap();
    assert!(md.contains("| CoDiMAD |") && md.contains("90.6"), "{md}");
    for f in [
        "training.png",
        "fig4_modes.png",
        "fig4_modes.json",
        "fig5_rollouts.png",
    ] {
        let p = dir.join("pursuit/figures").join(f);
        assert!(
            std::fs::metadata(&p)
                .map(|m| m.len() > 100)
                .unwrap_or(false),
            "{}",
            p.display()
        );
    }
    let fig4: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("pursuit/figures/fig4_modes.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(fig4["codimad_samples"], 200);

    // Up to date: nothing reruns.
    let second = pipeline(&dir, budget);
    assert!(!second.contains("done in"), "a stage reran:\n{second}");
    let skipped = second
        .lines()
        .filter(|l| l.starts_with("[pursuit") && l.contains("up to date"))
        .count();
    assert_eq!(skipped, 6, "{second}");

    // More evaluation episodes: only the evaluation reruns.
    let third = pipeline(
        &dir,
        &budget.replace(r#""eval_episodes": 4"#, r#""eval_episodes": 6"#),
    );
    let reran: Vec<&str> = third
        .lines()
        .filter(|l| l.starts_with("[pursuit") && l.contains("done in"))
        .collect();
    assert_eq!(reran.len(), 1, "{third}");
    assert!(reran[0].contains("evaluation"), "{third}");

    library_run(&dir);

    // A lower noise scale for the diffusion students: only the evaluation
    // reruns, and results.md says which sampler the table used.
    let low = budget
        .replace(r#""eval_episodes": 4"#, r#""eval_episodes": 6"#)
        .replace('}', r#", "noise_scale": 0.5}"#);
    let fourth = pipeline(&dir, &low);
    let reran: Vec<&str> = fourth
        .lines()
        .filter(|l| l.starts_with("[pursuit") && l.contains("done in"))
        .collect();
    assert!(
        reran.len() == 1 && reran[0].contains("evaluation"),
        "{fourth}"
    );
    let md = std::fs::read_to_string(dir.join("results.md")).unwrap();
    assert!(md.contains("initial noise scaled by 0.5"), "{md}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bad_noise_scale_is_refused_before_any_stage() {
    let dir = std::env::temp_dir().join(format!("codimad-pipeline-noise-{}", std::process::id()));
    let o = Command::new(env!("CARGO_BIN_EXE_codimad"))
        .args([
            "pipeline", "--task", "pursuit", "--preset", "demo", "--budget",
        ])
        .arg(r#"{"noise_scale": -1}"#)
        .arg("--out")
        .arg(&dir)
        .output()
        .expect("run codimad pipeline");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("noise_scale"), "{err}");
    assert!(!dir.exists(), "a refused pipeline wrote nothing");
}

/// Every stage's record, to see that nothing reran.
fn records(dir: &Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir.join("pursuit")).unwrap().flatten() {
        let p = e.path().join("stage.json");
        if let Ok(b) = std::fs::read(&p) {
            out.push((p, b));
        }
    }
    out.sort();
    out
}

/// The last run again as a library call: every stage is up to date (no
/// record rewritten), and the typed results are those results.json holds.
fn library_run(dir: &Path) {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let mut run = Pipeline::new(TaskKind::Pursuit, Preset::Demo, dir);
    run.oracle = Some(repo.join("checkpoints/pursuit/oracle"));
    run.budget = Budget {
        local_steps: 1600,
        record_episodes: 16,
        min_kept: 3,
        student_epochs: 1,
        eval_episodes: 6,
        ..Budget::preset(Preset::Demo)
    };
    let before = records(dir);
    assert_eq!(before.len(), 6, "{before:?}");
    let file = run.run().expect("the pipeline as a library");
    assert!(records(dir) == before, "a stage reran");
    let pursuit = &file.results["pursuit"];
    assert_eq!(pursuit.len(), Method::ALL.len());
    for (m, e) in pursuit {
        let seeds = match m {
            Method::Oracle | Method::MappoLocal => run.budget.eval_seeds,
            _ => run.budget.student_seeds,
        };
        assert_eq!((e.seeds, e.episodes), (seeds, 6), "{m:?}");
    }
    let on_disk: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("results.json")).unwrap()).unwrap();
    assert_eq!(serde_json::to_value(&file).unwrap(), on_disk);
}
