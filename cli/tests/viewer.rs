//! The viewer end to end: `--save-episodes` of eval and record (same
//! results with and without, readable replay files), and the page in a
//! real headless Chromium against `codimad watch`: robots are drawn (DOM and
//! pixels), the live stream advances, the inspector draws every channel, a
//! replay plays, the token in the address works and its absence is shown.
//! The screenshot goes to docs/img/viewer.png with CODIMAD_UPDATE_DOCS=1
//! (to a temp file otherwise).
//!
//! Chromium is driven over its DevTools pipe (`--remote-debugging-pipe`:
//! fds 3 and 4, no socket), which reads the page in real time; a
//! `--dump-dom` with a virtual-time budget never finishes while an event
//! stream is open. scripts/test.sh installs Debian's `chromium`; without
//! it the browser test fails (it does not skip).

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use codimad_server::http::viewer::frame::unbase64;
use codimad_server::http::viewer::replay;
use serde_json::{json, Value};

fn codimad(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_codimad"))
        .args(args)
        .output()
        .expect("run codimad")
}

fn ok(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "codimad failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn last_json(stdout: &str) -> Value {
    serde_json::from_str(stdout.lines().last().expect("output")).expect("last line is JSON")
}

/// A fresh folder under the system temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos();
        let p = std::env::temp_dir().join(format!("codimad-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }

    fn path(&self) -> &Path {
        &self.0
    }

    fn s(&self) -> &str {
        self.0.to_str().unwrap()
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn replay_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".replay.jsonl.gz"))
        .collect();
    v.sort();
    v
}

/// Every saved file is a whole episode: frame 0 at t = 0, one frame per
/// step, the last one ended, grids of every robot in every frame.
fn check_replay(path: &Path, task: &str) {
    let (h, frames) = replay::read(path).unwrap();
    assert_eq!(h.format, "codimad-replay");
    assert_eq!(h.frames, frames.len());
    assert_eq!(
        frames.len() as u32,
        h.summary.length + 1,
        "{}",
        path.display()
    );
    assert_eq!(frames[0].state.t, 0);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f.state.t as usize, k);
        let obs = f.obs.as_ref().expect("grids saved");
        assert_eq!(obs.robots, vec![0, 1, 2]);
        assert_eq!(obs.views.len(), 3);
    }
    let last = &frames.last().unwrap().state;
    assert!(last.done);
    assert!((last.metric - h.summary.metric).abs() < 1e-4);
    assert_eq!(last.collisions, h.summary.collisions);
    let name = path.file_name().unwrap().to_string_lossy();
    assert!(name.starts_with(&format!("{task}-")), "{name}");
}

#[test]
fn eval_saves_episodes_without_changing_the_results() {
    let oracle = repo().join("checkpoints/pursuit/oracle");
    let oracle = format!("oracle:{}", oracle.display());
    for (task, policy) in [("coverage", "scripted"), ("pursuit", oracle.as_str())] {
        let dir = TempDir::new("save");
        let args = [
            "eval",
            "--task",
            task,
            "--policy",
            policy,
            "--seeds",
            "2",
            "--episodes",
            "3",
            "--envs",
            "2",
            "--json",
        ];
        let plain = last_json(&ok(&codimad(&args)));
        let mut with: Vec<&str> = args.to_vec();
        with.extend(["--save-episodes", dir.s(), "--save-max", "4"]);
        let out = ok(&codimad(&with));
        assert!(
            out.contains(&format!("saved 4 episodes to {}", dir.s())),
            "{out}"
        );
        assert_eq!(
            last_json(&out),
            plain,
            "{task}: saving changed the evaluation"
        );
        let files = replay_files(dir.path());
        assert_eq!(files.len(), 4, "{files:?}");
        for f in &files {
            check_replay(f, task);
        }
    }
}

#[test]
fn record_saves_episodes_without_changing_the_dataset() {
    let oracle = repo().join("checkpoints/pursuit/oracle");
    let (a, b, saved) = (
        TempDir::new("rec-a"),
        TempDir::new("rec-b"),
        TempDir::new("rec-s"),
    );
    let args = |out: &str| {
        vec![
            "record".to_string(),
            "--oracle".into(),
            oracle.display().to_string(),
            "--episodes".into(),
            "3".into(),
            "--envs".into(),
            "2".into(),
            "--out".into(),
            out.to_string(),
        ]
    };
    let run = |v: Vec<String>| ok(&codimad(&v.iter().map(String::as_str).collect::<Vec<_>>()));
    run(args(a.s()));
    let mut with = args(b.s());
    with.extend([
        "--save-episodes".into(),
        saved.s().into(),
        "--save-max".into(),
        "2".into(),
    ]);
    let out = run(with);
    assert!(out.contains("saved 2 episodes"), "{out}");
    let manifest = |d: &TempDir| {
        let mut v: Value =
            serde_json::from_slice(&std::fs::read(d.path().join("manifest.json")).unwrap())
                .unwrap();
        // Shard names carry a time stamp.
        for s in v["shards"].as_array_mut().unwrap() {
            s["file"] = json!("");
        }
        v
    };
    assert_eq!(manifest(&a), manifest(&b), "saving changed the dataset");
    let files = replay_files(saved.path());
    assert_eq!(files.len(), 2);
    for f in &files {
        check_replay(f, "pursuit");
        assert!(replay::read_header(f)
            .unwrap()
            .policy
            .starts_with("oracle:"));
    }
}

// ---- the browser -----------------------------------------------------------

/// Chromium, or a failure that says how to get it.
fn chromium() -> PathBuf {
    if let Some(p) = std::env::var_os("CODIMAD_CHROMIUM") {
        return PathBuf::from(p);
    }
    std::env::var_os("PATH")
        .and_then(|p| {
            std::env::split_paths(&p)
                .map(|d| d.join("chromium"))
                .find(|c| c.is_file())
        })
        .unwrap_or_else(|| {
            panic!(
                "chromium is not installed, and the viewer's browser test needs it: \
                 run scripts/test.sh (it installs Debian's `chromium` with apt-get), \
                 or `sudo apt-get install chromium`, or set CODIMAD_CHROMIUM=/path/to/chromium"
            )
        })
}

/// The flags of the issue, a fresh profile, and the DevTools pipe.
const CHROMIUM_FLAGS: [&str; 7] = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
];

struct Browser {
    child: Child,
    to: ChildStdin,
    from: Receiver<Value>,
    next_id: u64,
    session: String,
    /// Exceptions and console errors of the page, for failure messages.
    log: Vec<String>,
    _profile: TempDir,
}

impl Browser {
    fn launch() -> Self {
        let bin = chromium();
        let profile = TempDir::new("chromium-profile");
        let mut args: Vec<String> = CHROMIUM_FLAGS.iter().map(|s| s.to_string()).collect();
        args.push(format!("--user-data-dir={}", profile.s()));
        args.push("--remote-debugging-pipe".into());
        args.push("about:blank".into());
        // The pipe is fds 3 (to Chromium) and 4 (from it): the shell moves
        // our stdin and stdout there.
        let mut child = Command::new("sh")
            .arg("-c")
            .arg(r#"exec 3<&0 4>&1 </dev/null >/dev/null; exec "$0" "$@""#)
            .arg(&bin)
            .args(&args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", bin.display()));
        let to = child.stdin.take().unwrap();
        let mut out = child.stdout.take().unwrap();
        let (tx, from) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            let mut chunk = [0u8; 65536];
            loop {
                let k = match out.read(&mut chunk) {
                    Ok(0) | Err(_) => return,
                    Ok(k) => k,
                };
                buf.extend_from_slice(&chunk[..k]);
                while let Some(end) = buf.iter().position(|&b| b == 0) {
                    let msg: Vec<u8> = buf.drain(..=end).collect();
                    if let Ok(v) = serde_json::from_slice::<Value>(&msg[..msg.len() - 1]) {
                        if tx.send(v).is_err() {
                            return;
                        }
                    }
                }
            }
        });
        let mut b = Self {
            child,
            to,
            from,
            next_id: 0,
            session: String::new(),
            log: Vec::new(),
            _profile: profile,
        };
        let deadline = Instant::now() + Duration::from_secs(30);
        let target = loop {
            let r = b.call("Target.getTargets", json!({}), false);
            let page = r["targetInfos"]
                .as_array()
                .and_then(|t| t.iter().find(|t| t["type"] == "page"))
                .map(|t| t["targetId"].as_str().unwrap_or("").to_string());
            if let Some(id) = page {
                break id;
            }
            assert!(Instant::now() < deadline, "chromium opened no page");
            std::thread::sleep(Duration::from_millis(100));
        };
        let r = b.call(
            "Target.attachToTarget",
            json!({"targetId": target, "flatten": true}),
            false,
        );
        b.session = r["sessionId"].as_str().expect("a session").to_string();
        b.call("Runtime.enable", json!({}), true);
        b.call("Page.enable", json!({}), true);
        b.call(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": 1280, "height": 1100, "deviceScaleFactor": 1, "mobile": false}),
            true,
        );
        b
    }

    fn note(&mut self, ev: &Value) {
        match ev["method"].as_str() {
            Some("Runtime.exceptionThrown") => self
                .log
                .push(format!("exception: {}", ev["params"]["exceptionDetails"])),
            Some("Runtime.consoleAPICalled") if ev["params"]["type"] == "error" => self
                .log
                .push(format!("console.error: {}", ev["params"]["args"])),
            _ => {}
        }
    }

    /// One DevTools command; its result.
    fn call(&mut self, method: &str, params: Value, on_page: bool) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if on_page {
            msg["sessionId"] = json!(self.session);
        }
        let mut bytes = serde_json::to_vec(&msg).unwrap();
        bytes.push(0);
        self.to.write_all(&bytes).expect("write to chromium");
        self.to.flush().unwrap();
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.from.recv_timeout(left) {
                Ok(v) if v["id"] == id => {
                    assert!(v.get("error").is_none(), "{method}: {}", v["error"]);
                    return v["result"].clone();
                }
                Ok(v) => self.note(&v),
                Err(RecvTimeoutError::Timeout) => panic!("chromium did not answer {method}"),
                Err(RecvTimeoutError::Disconnected) => panic!("chromium exited during {method}"),
            }
        }
    }

    fn eval(&mut self, expr: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({"expression": expr, "returnByValue": true}),
            true,
        );
        r["result"]["value"].clone()
    }

    fn goto(&mut self, url: &str) {
        self.call("Page.navigate", json!({"url": url}), true);
    }

    /// The page's own account of itself: `<body>`'s data attributes.
    fn dataset(&mut self) -> Value {
        self.eval("Object.assign({}, document.body ? document.body.dataset : {})")
    }

    /// Waits until `cond` (a JS expression) is true, else fails with what
    /// the page said.
    fn wait_for(&mut self, what: &str, cond: &str, secs: u64) {
        let deadline = Instant::now() + Duration::from_secs(secs);
        loop {
            if self.eval(&format!("!!({cond})")) == json!(true) {
                return;
            }
            if Instant::now() > deadline {
                let ds = self.dataset();
                panic!(
                    "the page never showed {what} ({cond}) within {secs} s; body data: {ds}; \
                     page errors: {:?}",
                    self.log
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn screenshot(&mut self) -> Vec<u8> {
        let r = self.call("Page.captureScreenshot", json!({"format": "png"}), true);
        unbase64(r["data"].as_str().expect("image data")).expect("base64 PNG")
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let mut bytes = serde_json::to_vec(&json!({"id": 0, "method": "Browser.close"})).unwrap();
        bytes.push(0);
        let _ = self.to.write_all(&bytes);
        let until = Instant::now() + Duration::from_secs(5);
        while Instant::now() < until {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `codimad watch` in the background, stopped with SIGTERM on drop.
struct Watch {
    child: Child,
    url: String,
}

impl Watch {
    fn start(args: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_codimad"))
            .arg("watch")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("run codimad watch");
        let mut line = String::new();
        BufReader::new(child.stdout.as_mut().unwrap())
            .read_line(&mut line)
            .unwrap();
        let url = line
            .trim()
            .strip_prefix("viewer: ")
            .unwrap_or_else(|| panic!("unexpected first line of watch: {line}"))
            .to_string();
        assert!(url.starts_with("http://127.0.0.1:"), "{url}");
        Self { child, url }
    }

    /// `http://127.0.0.1:PORT`.
    fn base(&self) -> String {
        let rest = &self.url["http://".len()..];
        format!("http://{}", &rest[..rest.find('/').unwrap()])
    }

    fn stop(mut self) -> String {
        let pid = self.child.id().to_string();
        assert!(Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success());
        let status = self.child.wait().unwrap();
        let mut rest = String::new();
        if let Some(mut o) = self.child.stdout.take() {
            o.read_to_string(&mut rest).unwrap();
        }
        assert!(status.success(), "watch exited with {status}: {rest}");
        rest
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Pixels of `img` (RGB or RGBA) inside `rect` (x, y, w, h) within 12 of `rgb`.
fn count_colour(png_bytes: &[u8], rect: [f64; 4], rgb: [u8; 3]) -> usize {
    let dec = png::Decoder::new(std::io::Cursor::new(png_bytes));
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let ch = match info.color_type {
        png::ColorType::Rgba => 4,
        png::ColorType::Rgb => 3,
        c => panic!("unexpected colour type {c:?}"),
    };
    let (w, h) = (info.width as usize, info.height as usize);
    let x0 = rect[0].max(0.0) as usize;
    let y0 = rect[1].max(0.0) as usize;
    let x1 = ((rect[0] + rect[2]) as usize).min(w);
    let y1 = ((rect[1] + rect[3]) as usize).min(h);
    let mut n = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            let k = (y * w + x) * ch;
            if (0..3).all(|c| (buf[k + c] as i32 - rgb[c] as i32).abs() <= 12) {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn the_viewer_works_in_a_real_browser() {
    let t0 = Instant::now();
    let bin = chromium();
    assert!(bin.is_file(), "{} is not a file", bin.display());
    // A replay of a box-pushing episode, and a live coverage session.
    let replays = TempDir::new("viewer-replays");
    ok(&codimad(&[
        "eval",
        "--task",
        "box",
        "--policy",
        "scripted",
        "--seeds",
        "1",
        "--episodes",
        "1",
        "--save-episodes",
        replays.s(),
        "--save-max",
        "1",
    ]));
    let files = replay_files(replays.path());
    assert_eq!(files.len(), 1);
    let replay_name = files[0].file_name().unwrap().to_string_lossy().into_owned();
    let watch = Watch::start(&[
        "--task",
        "coverage",
        "--policy",
        "scripted",
        "--envs",
        "2",
        "--seed",
        "3",
        "--fps",
        "20",
        "--no-open",
        "--replays",
        replays.s(),
        "--token",
        "t0k/en",
    ]);
    assert!(
        watch.url.contains("?token=t0k%2Fen#/live/"),
        "{}",
        watch.url
    );
    let sid = watch.url.rsplit('/').nth(1).unwrap().to_string();
    let base = watch.base();
    let mut b = Browser::launch();

    // Without the token the page says so.
    b.goto(&format!("{base}/"));
    b.wait_for("the missing token", "document.body.dataset.status === 'error' && (document.body.dataset.error || '').includes('unauthorized')", 20);

    // The home page lists the session and the replay.
    b.goto(&format!("{base}/?token=t0k%2Fen#/"));
    b.wait_for("the lists", "document.body.dataset.mode === 'home' && document.body.dataset.sessions === '1' && document.body.dataset.replays === '1'", 20);
    let shown = "(id) => getComputedStyle(document.getElementById(id)).display !== 'none'";
    assert_eq!(
        b.eval(&format!("[({shown})('home'), ({shown})('view')]")),
        json!([true, false])
    );
    let text = b.eval("document.getElementById('sessions').textContent + document.getElementById('replays').textContent");
    let text = text.as_str().unwrap_or("");
    assert!(text.contains(&sid) && text.contains(&replay_name), "{text}");

    // Live: frames arrive, the step counter moves, robots and grids are drawn.
    b.goto(&watch.url);
    b.wait_for("live frames", "document.body.dataset.mode === 'live' && +document.body.dataset.frames >= 5 && +document.body.dataset.t > +document.body.dataset.firstT", 30);
    assert_eq!(
        b.eval(&format!("[({shown})('home'), ({shown})('view')]")),
        json!([false, true])
    );
    let ds = b.dataset();
    assert_eq!(ds["robots"], "3", "{ds}");
    assert_eq!(ds["grids"], "9", "{ds}"); // 2 + 3 oracle channels, 4 student ones
    assert_eq!(ds["task"], "coverage");
    let t1: i64 = ds["t"].as_str().unwrap().parse().unwrap();
    std::thread::sleep(Duration::from_millis(600));
    let t2: i64 = b.dataset()["t"].as_str().unwrap().parse().unwrap();
    assert!(t2 != t1, "the step counter did not move in 0.6 s ({t1})");
    let step_text = b.eval("document.getElementById('hud-step').textContent");
    assert!(
        step_text.as_str().unwrap_or("").contains(" / 200"),
        "{step_text}"
    );
    // Long enough for trails, then look at the pixels of the arena.
    b.wait_for("trails", "+document.body.dataset.frames >= 40", 30);
    let rect = b.eval("(() => { const r = document.getElementById('arena').getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; })()");
    let rect: Vec<f64> = rect
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let png = b.screenshot();
    let rect = [rect[0], rect[1], rect[2], rect[3]];
    for (r, rgb) in [[31, 119, 180], [255, 127, 14], [44, 160, 44]]
        .into_iter()
        .enumerate()
    {
        let n = count_colour(&png, rect, rgb);
        assert!(n >= 30, "robot {r} ({rgb:?}) is not drawn: {n} pixels");
    }
    assert!(
        count_colour(&png, rect, [90, 90, 90]) > 200,
        "no obstacle drawn"
    );
    assert!(
        count_colour(&png, rect, [205, 230, 205]) > 200,
        "no coverage map drawn"
    );
    // The screenshot of docs/viewer.md is refreshed on request only, so a
    // test run leaves the working tree clean; every run keeps one in target/.
    let shot = if std::env::var_os("CODIMAD_UPDATE_DOCS").is_some() {
        repo().join("docs/img/viewer.png")
    } else {
        std::env::temp_dir().join(format!("codimad-viewer-{}.png", std::process::id()))
    };
    std::fs::write(&shot, &png).unwrap();
    println!("screenshot: {}", shot.display());

    // Another env of the session, through the env selector's route.
    let env1 = format!("{}/1", watch.url.strip_suffix("/0").unwrap());
    b.goto(&env1);
    b.wait_for("env 1", "document.body.dataset.mode === 'live' && +document.body.dataset.frames >= 2 && document.getElementById('where').textContent.includes('env 1')", 20);

    // The replay plays by itself.
    b.goto(&format!("{base}/?token=t0k%2Fen#/replay/{replay_name}"));
    b.wait_for(
        "the replay playing",
        "document.body.dataset.mode === 'replay' && +document.body.dataset.frameIndex >= 5",
        30,
    );
    let ds = b.dataset();
    assert_eq!(ds["task"], "box");
    assert_eq!(ds["robots"], "3");
    assert_eq!(ds["grids"], "9");
    // Pause stops it.
    b.eval("document.getElementById('play').click()");
    let k1 = b.dataset()["frameIndex"].clone();
    std::thread::sleep(Duration::from_millis(400));
    assert_eq!(
        b.dataset()["frameIndex"],
        k1,
        "pause did not stop the replay"
    );
    assert!(b.log.is_empty(), "page errors: {:?}", b.log);
    drop(b);
    let rest = watch.stop();
    assert!(rest.contains("stopped after"), "{rest}");
    eprintln!("browser test took {:.1} s", t0.elapsed().as_secs_f64());
}
