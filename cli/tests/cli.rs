//! The `codimad` binary end to end: JSON outputs, PNG files, bad flags.

use std::process::Command;

fn codimad(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_codimad"))
        .args(args)
        .output()
        .expect("run codimad")
}

fn last_json(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout.clone()).unwrap();
    serde_json::from_str(stdout.lines().last().expect("output")).expect("last line is JSON")
}

#[test]
fn rollout_json_reports_the_metric() {
    let v = last_json(&codimad(&[
        "rollout",
        "--task",
        "box",
        "--policy",
        "scripted",
        "--episodes",
        "16",
        "--json",
    ]));
    assert_eq!(v["task"], "box");
    assert_eq!(v["episodes"], 16);
    assert_eq!(v["metric"], "success_rate");
    let m = v["metric_mean"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&m));
    assert!(v["collisions_mean"].as_f64().unwrap() >= 0.0);
    // Same seeds, same numbers.
    let again = last_json(&codimad(&[
        "rollout",
        "--task",
        "box",
        "--policy",
        "scripted",
        "--episodes",
        "16",
        "--json",
    ]));
    assert_eq!(v, again);
}

#[test]
fn the_scripted_teams_clearance_is_set_reported_and_checked() {
    let run = |cmd: &str| codimad(&cmd.split_whitespace().collect::<Vec<_>>());
    let roll = |extra: &str| {
        run(&format!(
            "rollout --task coverage --episodes 6 --envs 6 --json {extra}"
        ))
    };
    let default = last_json(&roll(""));
    let same = last_json(&roll("--clearance 0.5"));
    assert_eq!(default, same, "0.5 is the team as written");
    assert_eq!(default["clearance"], 0.5);
    let wide = last_json(&roll("--clearance 6"));
    assert_eq!(wide["clearance"], 6.0);
    let key = |v: &serde_json::Value| {
        ["metric_mean", "length_mean", "return_mean"].map(|k| v[k].as_f64().unwrap())
    };
    assert_ne!(
        key(&wide),
        key(&default),
        "a wider clearance steers differently"
    );
    for bad in ["-1", "NaN", "inf"] {
        let out = roll(&format!("--clearance={bad}"));
        assert!(!out.status.success(), "--clearance {bad} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("scripted.clearance"), "{err}");
    }
    // Where no scripted team runs, a clearance is refused, not ignored.
    for cmd in [
        "rollout --task coverage --policy random --episodes 2 --clearance 3",
        "eval --task coverage --policy random --seeds 1 --episodes 2 --clearance 3",
    ] {
        let out = run(cmd);
        assert!(!out.status.success(), "{cmd}");
        assert!(String::from_utf8_lossy(&out.stderr).contains("no scripted team"));
    }
    // eval runs the same team on its own seeds.
    let ev = |extra: &str| {
        last_json(&run(&format!(
            "eval --task coverage --policy scripted --seeds 1 --episodes 6 --envs 6 --json {extra}"
        )))
    };
    assert_ne!(ev("--clearance 6"), ev(""));
}

#[test]
fn bench_transport_rows_include_the_idle_step_and_refuse_a_zero_gap() {
    let args = [
        "bench",
        "transport",
        "--task",
        "pursuit",
        "--envs",
        "2",
        "--steps",
        "20",
        "--rounds",
        "2",
        "--only",
        "in-process,in-process-idle,tcp-floor",
        "--idle-us",
        "20000",
        "--json",
    ];
    let v = last_json(&codimad(&args));
    let rows = v["results"].as_array().expect("results");
    let names: Vec<&str> = rows
        .iter()
        .filter_map(|r| r["transport"].as_str())
        .collect();
    assert_eq!(names, ["in-process", "in-process-idle", "tcp-floor"]);
    for r in rows {
        assert_eq!(r["envs"], 2);
        let (p50, p99) = (r["p50_us"].as_f64().unwrap(), r["p99_us"].as_f64().unwrap());
        assert!(
            r["steps_per_s"].as_f64().unwrap() > 0.0 && p50 > 0.0 && p99 >= p50,
            "{r}"
        );
    }
    // The idle row times the step alone: the 20 ms sleeps are not in it (a
    // 2-env step takes well under a millisecond, so a timed sleep would
    // show; the gap is wide so that a loaded CI machine cannot reach it).
    let idle = &rows[1];
    assert!(idle["p50_us"].as_f64().unwrap() < 20_000.0, "{idle}");
    let mut zero = args.to_vec();
    zero[13] = "0";
    let out = codimad(&zero);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--idle-us"));
}

#[test]
fn bench_transport_in_flight_rows_step_m_envs_as_k_sessions() {
    let args = [
        "bench",
        "transport",
        "--task",
        "coverage",
        "--envs",
        "4",
        "--steps",
        "10",
        "--rounds",
        "1",
        "--in-flight",
        "2",
        "--only",
        "in-process,http-packed-inflight,zenoh-packed-inflight",
        "--threads",
        "--json",
    ];
    let out = codimad(&args);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(text.contains("cpu by thread"), "{text}");
    let v = last_json(&out);
    let rows = v["results"].as_array().expect("results");
    let names: Vec<&str> = rows
        .iter()
        .filter_map(|r| r["transport"].as_str())
        .collect();
    assert_eq!(
        names,
        [
            "in-process",
            "http-packed-inflight",
            "zenoh-packed-inflight"
        ]
    );
    for r in rows {
        assert_eq!(r["envs"], 4, "{r}");
        assert!(r["steps_per_s"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["cpu_us_per_env_step"].as_f64().unwrap() >= 0.0, "{r}");
        assert!(r["cpu_us_per_env_step_by_thread"].is_object(), "{r}");
    }
    assert_eq!(rows[0]["envs_per_request"], 4);
    assert_eq!(rows[1]["envs_per_request"], 2);
    assert_eq!(rows[2]["envs_per_request"], 2);
    // An M that K does not divide leaves the rows out, and says so.
    let mut odd = args.to_vec();
    odd[5] = "3";
    let out = codimad(&odd);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("left out at M=3"), "{text}");
    let v = last_json(&out);
    assert_eq!(v["results"].as_array().map(Vec::len), Some(1), "{v}");
}

#[test]
fn bench_env_json_has_the_documented_keys() {
    let v = last_json(&codimad(&[
        "bench", "env", "--task", "pursuit", "--envs", "4", "--steps", "20", "--json",
    ]));
    for k in [
        "task",
        "envs",
        "view",
        "env_steps_per_s",
        "agent_steps_per_s",
    ] {
        assert!(v.get(k).is_some(), "missing {k} in {v}");
    }
    assert_eq!(v["envs"], 4);
    assert_eq!(v["view"], "student");
    assert_eq!(v["encoding"], "f32");
    assert!(v["env_steps_per_s"].as_f64().unwrap() > 0.0);
    // Packed: the student view's 49,152 bytes per env-step shrink at
    // least tenfold (docs/benchmarks.md: about 800 on pursuit).
    let p = last_json(&codimad(&[
        "bench",
        "env",
        "--task",
        "pursuit",
        "--envs",
        "4",
        "--steps",
        "20",
        "--encoding",
        "packed",
        "--json",
    ]));
    assert_eq!(p["encoding"], "packed");
    let bytes = p["packed_bytes_per_env_step"].as_f64().unwrap();
    assert!(
        bytes > 0.0 && bytes < 4915.0,
        "{bytes} packed bytes per env-step"
    );
    // The student view rendered into bits packs to the bytes of the f32
    // view packed afterwards (the same envs and actions), on every task;
    // `bits` renders without packing.
    for task in ["coverage", "pursuit", "box"] {
        let run = |enc: &str| {
            last_json(&codimad(&[
                "bench",
                "env",
                "--task",
                task,
                "--envs",
                "4",
                "--steps",
                "20",
                "--encoding",
                enc,
                "--json",
            ]))
        };
        let (direct, after) = (run("packed"), run("packed-from-f32"));
        assert_eq!(
            direct["packed_bytes_per_env_step"], after["packed_bytes_per_env_step"],
            "{task}"
        );
        let bits = run("bits");
        assert_eq!(bits["encoding"], "bits");
        assert!(bits["packed_bytes_per_env_step"].is_null());
        assert!(bits["env_steps_per_s"].as_f64().unwrap() > 0.0);
    }
}

#[test]
fn render_obs_writes_a_png_per_task() {
    let dir = std::env::temp_dir().join(format!("codimad-render-{}", std::process::id()));
    let out = codimad(&["render-obs", "--out", dir.to_str().unwrap(), "--steps", "3"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for task in ["coverage", "pursuit", "box"] {
        for kind in ["obs", "arena"] {
            let p = dir.join(format!("{kind}_{task}.png"));
            let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        }
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bad_flags_fail_with_a_message() {
    let out = codimad(&["rollout", "--task", "soccer"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown task `soccer`"));
    let out = codimad(&[
        "rollout",
        "--task",
        "coverage",
        "--config",
        "{\"common\": {\"n_robots\": 12}}",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("common.n_robots"));
    let out = codimad(&["rollout", "--task", "coverage", "--config", "not json"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--config is not JSON"));
    let bench = |extra: &[&str]| {
        let mut args = vec!["bench", "env", "--task", "pursuit", "--envs", "2"];
        args.extend_from_slice(extra);
        codimad(&args)
    };
    let out = bench(&["--view", "none", "--encoding", "packed"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs a view to pack"));
    let out = bench(&["--view", "oracle", "--encoding", "bits"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("pick --view student or all"));
    // Coverage on a student grid coarser than its coverage cells draws
    // shares, which bits cannot hold; `packed` there packs the f32 view
    // instead, as the server does.
    let coarse = |encoding: &str| {
        let config = "{\"common\": {\"sensing_radius\": 120}}";
        codimad(&[
            "bench",
            "env",
            "--task",
            "coverage",
            "--envs",
            "2",
            "--steps",
            "5",
            "--encoding",
            encoding,
            "--config",
            config,
        ])
    };
    let out = coarse("bits");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("not exact in bits"),
        "{err}"
    );
    let out = coarse("packed");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = bench(&["--steps", "0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--steps"));
}

/// `eval --first-seed` names and plays other evaluation seeds, and
/// `--student-noise per-episode` and `--noise-scale` change a diffusion
/// student's episodes.
#[test]
fn eval_takes_a_first_seed_and_a_noise_mode() {
    let student = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../checkpoints/pursuit/codimad-no-rnn-s0"
    );
    let policy = format!("codimad-no-rnn:{student}");
    let eval = |extra: &[&str]| {
        let mut args = vec!["eval", "--task", "pursuit", "--policy", &policy];
        args.extend_from_slice(&["--seeds", "1", "--episodes", "2", "--envs", "2", "--json"]);
        args.extend_from_slice(extra);
        codimad(&args)
    };
    let base = eval(&[]);
    let first = eval(&["--first-seed", "10"]);
    let held = eval(&["--student-noise", "per-episode"]);
    assert!(String::from_utf8_lossy(&first.stdout).contains("seed 10: capture_rate"));
    let (base, first, held) = (last_json(&base), last_json(&first), last_json(&held));
    let ret = |v: &serde_json::Value| v["per_seed"][0]["return_mean"].as_f64().unwrap();
    assert_ne!(
        ret(&base),
        ret(&first),
        "another evaluation seed, the same episodes"
    );
    assert_ne!(ret(&base), ret(&held), "per-episode noise changed nothing");
    assert_eq!(
        ret(&base),
        ret(&last_json(&eval(&["--student-noise", "per-step"])))
    );
    let bad = eval(&["--student-noise", "sometimes"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("per-step, per-episode"));
    assert_eq!(held["student_noise"], "per-episode");
    assert_eq!(
        (first["first_seed"].as_u64(), base["first_seed"].as_u64()),
        (Some(10), Some(0))
    );
    let out = codimad(&[
        "eval",
        "--task",
        "pursuit",
        "--policy",
        "scripted",
        "--episodes",
        "1",
        "--student-noise",
        "per-episode",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("apply to diffusion students"));
    // The noise scale: 1 is the default sampler, 0 another (deterministic)
    // one; it is recorded, and a negative scale is refused.
    let zero = last_json(&eval(&["--noise-scale", "0"]));
    assert_ne!(ret(&base), ret(&zero), "noise scale 0 changed nothing");
    assert_eq!(ret(&base), ret(&last_json(&eval(&["--noise-scale", "1"]))));
    assert_eq!(zero["noise_scale"].as_f64(), Some(0.0));
    let bad = eval(&["--noise-scale=-1"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("noise scale"));
    let bad = eval(&["--first-seed", "18446744073709551615"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--first-seed"));
}

/// Asserts that the command given `args` failed and said `says`.
fn assert_refused(out: &std::process::Output, says: &str, args: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains(says),
        "{args:?}: {err}"
    );
}

/// `record --driver` (DAgger): a shipped student steers, the scripted team
/// labels, and `--append` adds the part to the dataset; a driver of another
/// task or a team as driver is refused.
#[test]
fn record_with_a_driver_appends_a_labelled_part() {
    let dir = std::env::temp_dir().join(format!("codimad-rec-dagger-{}", std::process::id()));
    let out = dir.to_str().unwrap();
    let ckpt = |p: &str| format!("{}/../checkpoints/{p}", env!("CARGO_MANIFEST_DIR"));
    let driver = format!("bc-rnn:{}", ckpt("coverage/bc-rnn-s0"));
    let rec = |extra: &[&str]| {
        let mut args = vec!["record", "--scripted", "coverage", "--episodes", "2"];
        args.extend_from_slice(&["--envs", "2", "--out", out]);
        args.extend_from_slice(extra);
        codimad(&args)
    };
    let first = rec(&[]);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let dagger = rec(&[
        "--driver", &driver, "--keep", "all", "--append", "--seed", "9",
    ]);
    assert!(
        dagger.status.success(),
        "{}",
        String::from_utf8_lossy(&dagger.stderr)
    );
    let said = String::from_utf8_lossy(&dagger.stdout);
    assert!(said.starts_with("added 2 of 2 episodes"), "{said}");
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    let parts = m["parts"].as_array().unwrap();
    assert_eq!(parts.len(), 2);
    assert_eq!(parts[0]["driver"], "teacher");
    assert_eq!(parts[1]["driver"], driver.as_str());
    assert_eq!(
        (
            parts[1]["keep"].as_str(),
            parts[1]["episodes_kept"].as_u64()
        ),
        (Some("all"), Some(2))
    );
    assert_eq!(
        m["rows"].as_u64(),
        Some(parts[0]["rows"].as_u64().unwrap() + parts[1]["rows"].as_u64().unwrap())
    );
    let pursuit = format!("bc-rnn:{}", ckpt("pursuit/bc-rnn-s0"));
    for (extra, says) in [
        (
            vec!["--driver", pursuit.as_str(), "--append"],
            "not `coverage`",
        ),
        (vec!["--driver", "scripted", "--append"], "learned policy"),
        (
            vec!["--driver", "bc-rnn:/nonexistent", "--append"],
            "/nonexistent",
        ),
        (
            vec!["--driver-noise-scale", "0.5", "--append"],
            "give --driver",
        ),
    ] {
        assert_refused(&rec(&extra), says, &extra);
    }
    let again: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(again, m, "a refused recording changed nothing");
    std::fs::remove_dir_all(&dir).ok();
    // --append without a dataset to add to is refused, and writes nothing.
    let args = ["--driver", &driver, "--append"];
    assert_refused(&rec(&args), "holds none", &args);
    assert!(!dir.exists());
}

#[test]
fn record_scripted_writes_a_dataset_and_refuses_what_it_cannot_do() {
    let dir = std::env::temp_dir().join(format!("codimad-rec-scripted-{}", std::process::id()));
    let out = dir.to_str().unwrap();
    // Records with the team (default, or at `clearance`) and returns the
    // teacher its manifest names.
    let record = |extra: &[&str]| {
        let mut args = vec![
            "record",
            "--scripted",
            "pursuit",
            "--episodes",
            "4",
            "--envs",
            "2",
            "--out",
            out,
        ];
        args.extend_from_slice(extra);
        let ok = codimad(&args);
        assert!(
            ok.status.success(),
            "{}",
            String::from_utf8_lossy(&ok.stderr)
        );
        assert!(String::from_utf8_lossy(&ok.stdout).starts_with("pursuit: 4 episodes, kept "));
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(m["task"].as_str(), Some("pursuit"));
        std::fs::remove_dir_all(&dir).ok();
        m["oracle"].as_str().map(String::from)
    };
    assert_eq!(record(&[]).as_deref(), Some("scripted"));
    // Another clearance is another teacher, and the manifest says which.
    assert_eq!(
        record(&["--clearance", "4"]).as_deref(),
        Some("scripted:clearance=4")
    );
    for (args, says) in [
        (
            vec![
                "record",
                "--scripted",
                "box",
                "--server",
                "http://127.0.0.1:9",
                "--out",
                out,
            ],
            "--scripted reads the simulation's state",
        ),
        (vec!["record", "--out", out], "--oracle"),
        (
            vec!["record", "--scripted", "box", "--oracle", "x", "--out", out],
            "cannot be used with",
        ),
        (
            vec!["record", "--scripted", "soccer", "--out", out],
            "soccer",
        ),
        (
            vec!["record", "--oracle", "x", "--clearance", "3", "--out", out],
            "no scripted team",
        ),
        (
            vec![
                "record",
                "--scripted",
                "box",
                "--clearance=-2",
                "--out",
                out,
            ],
            "scripted.clearance",
        ),
    ] {
        assert_refused(&codimad(&args), says, &args);
    }
    assert!(!dir.exists(), "a refused recording wrote nothing");
}

/// `train-mappo --resume` goes on with the checkpoint's task config (with
/// `--config` on top), not this version's defaults, and refuses a
/// checkpoint of another task.
#[test]
fn train_mappo_resume_keeps_the_checkpoint_task_config() {
    let dir = std::env::temp_dir().join(format!("codimad-cli-resume-{}", std::process::id()));
    let out = dir.to_str().unwrap();
    let mappo = r#"{"num_envs": 2, "rollout_len": 10, "eval_episodes": 2, "eval_every": 0}"#;
    let train = |steps: &str, config: Option<&str>, task: &str, resume: bool| {
        let mut args = vec![
            "train-mappo",
            "--task",
            task,
            "--preset",
            "demo",
            "--steps",
            steps,
            "--mappo",
            mappo,
            "--out",
            out,
        ];
        if let Some(c) = config {
            args.extend(["--config", c]);
        }
        if resume {
            args.push("--resume");
        }
        codimad(&args)
    };
    let env = || {
        let text = std::fs::read_to_string(dir.join("checkpoint/model.json")).unwrap();
        let meta: serde_json::Value = serde_json::from_str(&text).unwrap();
        meta["env"]["common"].clone()
    };
    let ok = |out: std::process::Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let (penalty, near) = (
        r#"{"common": {"collision_penalty": 1.5}}"#,
        r#"{"common": {"proximity_penalty": 0.5}}"#,
    );
    ok(train("20", Some(penalty), "box", false));
    assert_eq!(env()["collision_penalty"], 1.5);
    // Resumed without --config: the checkpoint's penalty, not the default 3.
    ok(train("40", None, "box", true));
    assert_eq!(env()["collision_penalty"], 1.5);
    // With --config: merged on top of the checkpoint's.
    ok(train("60", Some(near), "box", true));
    assert_eq!(env()["collision_penalty"], 1.5);
    assert_eq!(env()["proximity_penalty"], 0.5);
    let other = train("80", None, "pursuit", true);
    assert_refused(
        &other,
        "was trained on box, not pursuit",
        &["train-mappo", "--resume"],
    );
    std::fs::remove_dir_all(&dir).ok();
}
