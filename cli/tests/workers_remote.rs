//! Every worker subcommand is a client of any server: `codimad record`,
//! `codimad eval` and `codimad watch` against a separate `codimad serve`
//! (with a token), over HTTP and over zenoh. Same seeds, same bits: the
//! recorded shards and the evaluation figures equal those of the
//! in-process run.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{free_port, Server};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn codimad(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_codimad"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "codimad {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn last_json(out: &Output) -> serde_json::Value {
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.lines().last().unwrap()).unwrap()
}

/// A dataset folder as its manifest (shard file names, which carry a
/// time tag, left out) and the bytes of its shards in manifest order.
fn dataset(dir: &Path) -> (serde_json::Value, Vec<Vec<u8>>) {
    let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    let mut m: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut shards = Vec::new();
    for s in m["shards"].as_array_mut().unwrap() {
        let file = s["file"].as_str().unwrap().to_string();
        shards.push(std::fs::read(dir.join(&file)).unwrap());
        s["file"] = serde_json::Value::Null;
    }
    (m, shards)
}

#[test]
fn record_eval_and_watch_run_on_a_separate_server() {
    let (http_port, zenoh_port) = (free_port(), free_port());
    let http = format!("127.0.0.1:{http_port}");
    let zenoh = format!("tcp/127.0.0.1:{zenoh_port}");
    let server = Server::start(&[
        "--http",
        &http,
        "--zenoh",
        &zenoh,
        "--server-id",
        "workers",
        "--token",
        "tk",
    ]);
    let remotes = [
        format!("http://{http}"),
        format!("zenoh:{zenoh}?server=workers"),
    ];
    let tmp = std::env::temp_dir().join(format!("codimad-workers-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let oracle = repo().join("checkpoints/pursuit/oracle");
    let student = repo().join("checkpoints/pursuit/bc-rnn-s0");
    let (oracle, student) = (oracle.to_str().unwrap(), student.to_str().unwrap());
    let policy = format!("bc-rnn:{student}");

    // record: the same shards, byte for byte.
    let record = |server: &str, out: &Path| {
        let mut args = vec![
            "record",
            "--oracle",
            oracle,
            "--episodes",
            "6",
            "--envs",
            "3",
        ];
        args.extend(["--keep", "cut-at-collision"]);
        args.extend([
            "--out",
            out.to_str().unwrap(),
            "--server",
            server,
            "--server-token",
            "tk",
        ]);
        codimad(&args)
    };
    record("in-process", &tmp.join("local"));
    let local = dataset(&tmp.join("local"));
    assert!(!local.1.is_empty(), "no shards: {}", local.0);
    for (i, r) in remotes.iter().enumerate() {
        let dir = tmp.join(format!("remote{i}"));
        record(r, &dir);
        let got = dataset(&dir);
        assert_eq!(got.0, local.0, "the manifest recorded on {r} differs");
        assert!(got.1 == local.1, "the shards recorded on {r} differ");
    }

    // eval: the same figures.
    let eval = |server: &str| {
        let out = codimad(&[
            "eval",
            "--task",
            "pursuit",
            "--policy",
            &policy,
            "--seeds",
            "1",
            "--episodes",
            "4",
            "--envs",
            "2",
            "--json",
            "--server",
            server,
            "--server-token",
            "tk",
        ]);
        last_json(&out)["per_seed"].clone()
    };
    let want = eval("in-process");
    assert_eq!(want[0]["episodes"], 4);
    for r in &remotes {
        assert_eq!(eval(r), want, "eval on {r}");
    }

    // watch: a learned policy on the server's session, to the episode count.
    for r in &remotes {
        let out = codimad(&[
            "watch",
            "--task",
            "pursuit",
            "--policy",
            &policy,
            "--episodes",
            "1",
            "--fps",
            "100000",
            "--no-open",
            "--server",
            r,
            "--token",
            "tk",
        ]);
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("stopped after 1 episodes"), "{r}: {text}");
        if r.starts_with("http") {
            assert!(
                text.contains(&format!("viewer: http://{http}/?token=tk#/live/")),
                "{text}"
            );
        }
    }
    // A bad --server is refused with the values it takes.
    let bad = Command::new(env!("CARGO_BIN_EXE_codimad"))
        .args([
            "eval", "--task", "pursuit", "--policy", &policy, "--server", "ftp://x",
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("zenoh:tcp/HOST:PORT"));
    let _ = std::fs::remove_dir_all(&tmp);
    assert!(server.stop().success());
}
