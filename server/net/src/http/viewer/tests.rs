//! The viewer routes over the router (no socket) and, for the event
//! stream and shutdown, over a real loopback server.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use codimad_sim::{TaskKind, View};
use http_body_util::BodyExt;
use tower::ServiceExt;

use super::frame::{dequantise, unbase64, Frame, ObsGrids};
use super::replay::{self, ReplayFrame, ReplayHeader};
use crate::http::{app, AppState, BackgroundServer};
use crate::{CreateBatch, Limits, Service};

fn batch(task: TaskKind, m: usize, views: &[View]) -> CreateBatch {
    let mut c = CreateBatch::new(task, m);
    c.views = views.to_vec();
    c.seed = 11;
    c
}

const GRIDS: [View; 3] = [View::OracleLocal, View::OracleGlobal, View::Student];

async fn get(
    state: &AppState,
    uri: &str,
    headers: &[(&str, &str)],
) -> (StatusCode, Vec<(String, String)>, Vec<u8>) {
    let mut req = Request::builder().method("GET").uri(uri);
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    let resp = app(state.clone())
        .oneshot(req.body(Body::empty()).unwrap())
        .await
        .unwrap();
    let status = resp.status();
    let hs = resp
        .headers()
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_str().unwrap_or("").to_string()))
        .collect();
    let body = resp
        .into_body()
        .collect()
        .await
        .unwrap()
        .to_bytes()
        .to_vec();
    (status, hs, body)
}

fn json(body: &[u8]) -> serde_json::Value {
    serde_json::from_slice(body)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(body)))
}

fn code(body: &[u8]) -> String {
    json(body)["code"].as_str().unwrap_or("").to_string()
}

fn head<'a>(hs: &'a [(String, String)], name: &str) -> Option<&'a str> {
    hs.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
}

#[tokio::test]
async fn frame_has_the_documented_shape() {
    let svc = Service::default();
    let id = svc
        .create(batch(TaskKind::Coverage, 2, &GRIDS))
        .unwrap()
        .session_id;
    let state = AppState::new(svc.clone());
    let (st, hs, body) = get(
        &state,
        &format!("/v1/sessions/{id}/envs/1/frame?robot=2"),
        &[],
    )
    .await;
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&body));
    assert!(head(&hs, "content-type")
        .unwrap()
        .starts_with("application/json"));
    let v = json(&body);
    assert_eq!(v["session"], id.as_str());
    assert_eq!(v["env"], 1);
    assert_eq!(v["num_envs"], 2);
    let scene = &v["scene"];
    assert_eq!(scene["task"], "coverage");
    assert_eq!(scene["metric"], "coverage_rate");
    assert_eq!(scene["seed"], 12); // env 1 of a batch seeded 11
    assert_eq!(scene["n_robots"], 3);
    assert_eq!(scene["side"], 40);
    assert!(scene["obstacles"]
        .as_array()
        .unwrap()
        .iter()
        .all(|o| o["center"].as_array().unwrap().len() == 2));
    let s = &v["state"];
    assert_eq!(s["t"], 0);
    assert_eq!(s["done"], false);
    assert_eq!(s["positions"].as_array().unwrap().len(), 3);
    assert_eq!(s["velocities"].as_array().unwrap().len(), 3);
    assert_eq!(s["uncovered"].as_str().unwrap().len(), 400); // 40 x 40 cells, 4 per digit
    assert!(v["last_episode"].is_null());
    // The grids of robot 2, equal to the batch's buffers up to quantisation.
    let f: Frame = serde_json::from_value(v.clone()).unwrap();
    let obs: ObsGrids = f.obs.unwrap();
    assert_eq!(obs.robots, vec![2]);
    let names: Vec<&str> = obs.views.iter().map(|o| o.name.as_str()).collect();
    assert_eq!(names, ["oracle_local", "oracle_global", "student"]);
    svc.inspect(&id, |b| {
        for o in &obs.views {
            let view: View = o.name.parse().unwrap();
            let bytes = unbase64(&o.data).unwrap();
            assert_eq!(bytes.len(), o.channels * 1024);
            let per = o.channels * 1024;
            let want = &b.buffers().view(view)[(3 + 2) * per..(3 + 3) * per];
            for (k, (&q, &x)) in bytes.iter().zip(want).enumerate() {
                let r = o.ranges[k / 1024];
                assert!((dequantise(q, r) - x.clamp(r[0], r[1])).abs() <= (r[1] - r[0]) / 500.0);
            }
        }
    })
    .unwrap();
    // obs=false leaves the grids out.
    let (_, _, body) = get(
        &state,
        &format!("/v1/sessions/{id}/envs/0/frame?obs=false"),
        &[],
    )
    .await;
    assert!(json(&body)["obs"].is_null());
    // A session without grid views answers an empty view list.
    let bare = svc
        .create(batch(TaskKind::BoxPushing, 1, &[View::State]))
        .unwrap()
        .session_id;
    let (_, _, body) = get(&state, &format!("/v1/sessions/{bare}/envs/0/frame"), &[]).await;
    let v = json(&body);
    assert_eq!(v["obs"]["views"].as_array().unwrap().len(), 0);
    assert_eq!(v["scene"]["task"], "box");
    assert!(v["state"]["box"]["center"].is_array());
    assert!(v["scene"]["goal"].is_array());
}

#[tokio::test]
async fn reading_frames_changes_nothing() {
    // Two twin sessions; one is read many times between steps, the other
    // never. They must stay bit-identical, and reads must not keep a
    // session alive.
    let svc = Service::new(Limits {
        idle_ttl: Duration::from_millis(300),
        ..Limits::default()
    });
    let a = svc
        .create(batch(TaskKind::Pursuit, 2, &GRIDS))
        .unwrap()
        .session_id;
    let b = svc
        .create(batch(TaskKind::Pursuit, 2, &GRIDS))
        .unwrap()
        .session_id;
    let state = AppState::new(svc.clone());
    let actions: Vec<f32> = (0..2 * 3 * 2)
        .map(|k| (k as f32 * 7.3) % 50.0 - 25.0)
        .collect();
    for _ in 0..5 {
        for _ in 0..3 {
            let (st, _, body) = get(&state, &format!("/v1/sessions/{a}/envs/1/frame"), &[]).await;
            assert_eq!(st, 200);
            let t = json(&body)["state"]["t"].as_u64().unwrap();
            let (_, _, again) = get(&state, &format!("/v1/sessions/{a}/envs/1/frame"), &[]).await;
            assert_eq!(json(&again)["state"]["t"].as_u64().unwrap(), t);
        }
        let ra = svc.step(&a, &actions, |e| Ok(e.buffers().clone())).unwrap();
        let rb = svc.step(&b, &actions, |e| Ok(e.buffers().clone())).unwrap();
        assert_eq!(ra.reward, rb.reward);
        assert_eq!(ra.student, rb.student);
        assert_eq!(ra.oracle_global, rb.oracle_global);
    }
    let (_, _, body) = get(&state, &format!("/v1/sessions/{a}/envs/0/frame"), &[]).await;
    assert_eq!(json(&body)["state"]["t"], 5);
    // Only reads for longer than the TTL: both sessions expire.
    let until = std::time::Instant::now() + Duration::from_millis(450);
    while std::time::Instant::now() < until {
        get(&state, &format!("/v1/sessions/{a}/envs/0/frame"), &[]).await;
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(svc.evict_idle(), 2);
}

#[tokio::test]
async fn unknown_sessions_envs_and_robots_are_errors() {
    let svc = Service::default();
    let id = svc
        .create(batch(TaskKind::Coverage, 2, &GRIDS))
        .unwrap()
        .session_id;
    let state = AppState::new(svc.clone());
    for (uri, status, want) in [
        (
            "/v1/sessions/nosuch/envs/0/frame".to_string(),
            404,
            "unknown_session",
        ),
        (
            "/v1/sessions/nosuch/envs/0/stream".to_string(),
            404,
            "unknown_session",
        ),
        (format!("/v1/sessions/{id}/envs/2/frame"), 404, "not_found"),
        (format!("/v1/sessions/{id}/envs/2/stream"), 404, "not_found"),
        (
            format!("/v1/sessions/{id}/envs/x/frame"),
            400,
            "bad_request",
        ),
        (
            format!("/v1/sessions/{id}/envs/0/frame?robot=3"),
            400,
            "bad_request",
        ),
        (
            format!("/v1/sessions/{id}/envs/0/frame?bogus=1"),
            400,
            "bad_request",
        ),
        (
            format!("/v1/sessions/{id}/envs/0/stream?fps=0"),
            400,
            "bad_request",
        ),
        ("/v1/replays/nosuch.jsonl".to_string(), 404, "not_found"),
    ] {
        let (st, hs, body) = get(&state, &uri, &[]).await;
        assert_eq!(
            st.as_u16(),
            status,
            "{uri}: {}",
            String::from_utf8_lossy(&body)
        );
        assert_eq!(code(&body), want, "{uri}");
        assert!(
            head(&hs, "content-type")
                .unwrap()
                .starts_with("application/json"),
            "{uri}"
        );
    }
    svc.close(&id).unwrap();
    let (st, _, body) = get(&state, &format!("/v1/sessions/{id}/envs/0/frame"), &[]).await;
    assert_eq!((st.as_u16(), code(&body).as_str()), (410, "session_closed"));
}

#[tokio::test]
async fn the_token_is_enforced_and_accepted_in_the_query_on_viewer_routes_only() {
    let svc = Service::default();
    let id = svc
        .create(batch(TaskKind::Pursuit, 1, &GRIDS))
        .unwrap()
        .session_id;
    let state = AppState::new(svc.with_token(Some("s3cr/t".into())));
    let frame = format!("/v1/sessions/{id}/envs/0/frame");
    for uri in [frame.as_str(), "/v1/sessions", "/v1/replays"] {
        let (st, _, body) = get(&state, uri, &[]).await;
        assert_eq!(
            (st.as_u16(), code(&body).as_str()),
            (401, "unauthorized"),
            "{uri}"
        );
        let (st, _, _) = get(&state, uri, &[("authorization", "Bearer s3cr/t")]).await;
        assert_eq!(st, 200, "{uri} with the header");
        let sep = if uri.contains('?') { '&' } else { '?' };
        let (st, _, _) = get(&state, &format!("{uri}{sep}token=s3cr%2Ft"), &[]).await;
        assert_eq!(st, 200, "{uri} with ?token=");
        let (st, _, _) = get(&state, &format!("{uri}{sep}token=wrong"), &[]).await;
        assert_eq!(st, 401, "{uri} with a wrong ?token=");
    }
    let (st, _, _) = get(
        &state,
        &format!("/v1/sessions/{id}/envs/0/stream?token=nope"),
        &[],
    )
    .await;
    assert_eq!(st, 401);
    // Other routes take the header only.
    let (st, _, _) = get(&state, &format!("/v1/sessions/{id}?token=s3cr%2Ft"), &[]).await;
    assert_eq!(st, 401);
    let (st, _, _) = get(&state, "/v1/info?token=s3cr%2Ft", &[]).await;
    assert_eq!(st, 401);
    // The page and its assets need no token.
    for (uri, ct) in [
        ("/", "text/html"),
        ("/viewer/app.js", "text/javascript"),
        ("/viewer/style.css", "text/css"),
    ] {
        let (st, hs, body) = get(&state, uri, &[]).await;
        assert_eq!(st, 200, "{uri}");
        assert!(head(&hs, "content-type").unwrap().starts_with(ct), "{uri}");
        let text = String::from_utf8(body).unwrap();
        assert!(
            !text.contains("http://") && !text.contains("https://"),
            "{uri} refers to another site"
        );
    }
}

fn temp_dir(tag: &str) -> PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    let d = std::env::temp_dir().join(format!(
        "codimad-viewer-{tag}-{}-{nanos}",
        std::process::id()
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn a_replay(steps: usize) -> (ReplayHeader, Vec<ReplayFrame>) {
    let mut env = codimad_sim::VecEnv::new(codimad_sim::BatchConfig {
        env: codimad_sim::EnvConfig::new(TaskKind::Pursuit),
        num_envs: 1,
        seed: 5,
        views: codimad_sim::ViewSet::of(&GRIDS),
        autoreset: codimad_sim::AutoresetMode::Disabled,
    })
    .unwrap();
    let grids = |e: &codimad_sim::VecEnv| {
        Some(ObsGrids::of(
            e.buffers(),
            e.config().views,
            0,
            3,
            &[0, 1, 2],
        ))
    };
    let mut frames = vec![ReplayFrame {
        state: super::frame::State::of(&env.envs()[0], 0.0),
        obs: grids(&env),
    }];
    for _ in 0..steps {
        env.step(&[10.0, 0.0, 0.0, 10.0, -10.0, 0.0]).unwrap();
        frames.push(ReplayFrame {
            state: super::frame::State::of(&env.envs()[0], env.buffers().reward[0]),
            obs: grids(&env),
        });
    }
    let header = ReplayHeader {
        format: replay::REPLAY_FORMAT.into(),
        version: replay::REPLAY_VERSION,
        source: "test".into(),
        policy: "fixed".into(),
        frames: frames.len(),
        summary: env.envs()[0].episode_info(),
        scene: super::frame::Scene::of(&env.envs()[0]),
    };
    (header, frames)
}

#[tokio::test]
async fn replays_are_listed_and_served() {
    let dir = temp_dir("replays");
    let (h, frames) = a_replay(4);
    replay::write(&dir.join("b.replay.jsonl.gz"), &h, &frames).unwrap();
    replay::write(&dir.join("a.jsonl"), &h, &frames[..2]).unwrap();
    std::fs::write(dir.join("junk.jsonl"), "not json\n").unwrap();
    std::fs::write(dir.join("notes.txt"), "ignored").unwrap();
    assert_eq!(
        replay::read(&dir.join("b.replay.jsonl.gz")).unwrap(),
        (h.clone(), frames.clone())
    );
    let state = AppState::new(Service::default()).with_replays(Some(dir.clone()));
    let (st, _, body) = get(&state, "/v1/replays", &[]).await;
    assert_eq!(st, 200);
    let v = json(&body);
    assert_eq!(v["enabled"], true);
    let names: Vec<&str> = v["replays"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["a.jsonl", "b.replay.jsonl.gz"]);
    assert_eq!(v["replays"][1]["frames"], 5);
    assert_eq!(v["replays"][1]["task"], "pursuit");
    assert_eq!(v["replays"][1]["seed"], 5);
    // Stored gzip: sent as is to a client that accepts it, else decompressed.
    let (st, hs, gz) = get(
        &state,
        "/v1/replays/b.replay.jsonl.gz",
        &[("accept-encoding", "gzip, deflate, br")],
    )
    .await;
    assert_eq!(st, 200);
    assert_eq!(head(&hs, "content-encoding"), Some("gzip"));
    let (_, hs, plain) = get(&state, "/v1/replays/b.replay.jsonl.gz", &[]).await;
    assert_eq!(head(&hs, "content-encoding"), None);
    assert_eq!(replay::gunzip(&gz).unwrap(), plain);
    let text = String::from_utf8(plain).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 6);
    let first: ReplayHeader = serde_json::from_str(lines[0]).unwrap();
    assert_eq!(first, h);
    let (st, _, _) = get(&state, "/v1/replays/a.jsonl", &[]).await;
    assert_eq!(st, 200);
    for bad in ["..%2Fa.jsonl", ".a.jsonl", "a.txt"] {
        let (st, _, body) = get(&state, &format!("/v1/replays/{bad}"), &[]).await;
        assert_eq!(
            (st.as_u16(), code(&body).as_str()),
            (400, "bad_request"),
            "{bad}"
        );
    }
    // Without --replays: an empty, disabled list.
    let bare = AppState::new(Service::default());
    let (_, _, body) = get(&bare, "/v1/replays", &[]).await;
    assert_eq!(json(&body)["enabled"], false);
    let (st, _, _) = get(&bare, "/v1/replays/a.jsonl", &[]).await;
    assert_eq!(st, 404);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Reads one server-sent event (`event:`, `id:`, `data:` lines up to a
/// blank line), skipping keep-alive comments.
fn next_event(r: &mut impl BufRead) -> (String, String) {
    let (mut event, mut data) = (String::new(), String::new());
    loop {
        let mut line = String::new();
        assert!(r.read_line(&mut line).unwrap() > 0, "the stream ended");
        let line = line.trim_end_matches(['\r', '\n']);
        if line.is_empty() {
            if !event.is_empty() || !data.is_empty() {
                return (event, data);
            }
        } else if let Some(v) = line.strip_prefix("event:") {
            event = v.trim().to_string();
        } else if let Some(v) = line.strip_prefix("data:") {
            data.push_str(v.trim_start());
        }
    }
}

/// Skips the response head (and the chunk sizes of a chunked body, which
/// are lines of hex digits: they never look like event lines).
fn open_stream(addr: std::net::SocketAddr, path: &str) -> (String, BufReader<std::net::TcpStream>) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n"
    )
    .unwrap();
    let mut r = BufReader::new(s);
    let mut head = String::new();
    loop {
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        if line == "\r\n" || line.is_empty() {
            break;
        }
        head.push_str(&line);
    }
    (head, r)
}

#[test]
fn the_stream_sends_frames_as_the_env_moves_and_ends_with_the_session() {
    let server = BackgroundServer::spawn(Limits::default(), None).unwrap();
    let svc = server.service.clone();
    let id = svc
        .create(batch(TaskKind::BoxPushing, 1, &GRIDS))
        .unwrap()
        .session_id;
    let (head, mut r) = open_stream(
        server.addr,
        &format!("/v1/sessions/{id}/envs/0/stream?robot=1&fps=50"),
    );
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(
        head.to_ascii_lowercase()
            .contains("content-type: text/event-stream"),
        "{head}"
    );
    let (ev, data) = next_event(&mut r);
    assert_eq!(ev, "frame");
    let f: Frame = serde_json::from_str(&data).unwrap();
    assert_eq!(f.state.t, 0);
    assert_eq!(f.obs.unwrap().robots, vec![1]);
    for t in 1..=3 {
        svc.step(&id, &[5.0; 6], |_| Ok(())).unwrap();
        let (ev, data) = next_event(&mut r);
        assert_eq!(ev, "frame");
        let f: Frame = serde_json::from_str(&data).unwrap();
        assert_eq!(f.state.t, t);
    }
    svc.close(&id).unwrap();
    let (ev, data) = next_event(&mut r);
    assert_eq!(ev, "end");
    assert_eq!(json(data.as_bytes())["code"], "session_closed");
    // A stream left open does not hold up the shutdown.
    let id = svc
        .create(batch(TaskKind::BoxPushing, 1, &[]))
        .unwrap()
        .session_id;
    let (_, mut r2) = open_stream(server.addr, &format!("/v1/sessions/{id}/envs/0/stream"));
    assert_eq!(next_event(&mut r2).0, "frame");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        drop(server);
        let _ = tx.send(());
    });
    rx.recv_timeout(Duration::from_secs(10))
        .expect("the server did not stop with an event stream open");
}
