//! Over zenoh, every bad query gets an error reply with the same JSON
//! `{code, message}` as HTTP, the typed client error carries it, and the
//! server keeps serving another session exactly as an in-process twin.

mod util;

use std::time::Duration;

use codimad_client::{ClientError, EnvBatch, Format, LocalBatch, ZenohBatch, ZenohClient};
use codimad_server::{CreateBatch, ErrorCode, Limits};
use codimad_sim::TaskKind;
use util::{start_dual_server_with, zenoh_session, Mix, TestServer};
use zenoh::bytes::Encoding;
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

/// Sends a raw query; returns the error code of the error reply.
fn raw(
    session: &zenoh::Session,
    key: &str,
    encoding: Option<Encoding>,
    attachment: Option<&[u8]>,
    body: Option<&[u8]>,
) -> String {
    let mut get = session
        .get(key)
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(30));
    if let Some(b) = body {
        get = get.payload(b.to_vec());
    }
    if let Some(e) = encoding {
        get = get.encoding(e);
    }
    if let Some(a) = attachment {
        get = get.attachment(a.to_vec());
    }
    let reply = get.wait().unwrap().recv().expect("a reply");
    let err = reply.into_result().expect_err("an error reply");
    let v: serde_json::Value = serde_json::from_slice(&err.payload().to_bytes()).unwrap();
    assert!(v["message"].is_string(), "{v}");
    assert_eq!(*err.encoding(), Encoding::APPLICATION_JSON);
    v["code"].as_str().unwrap().to_string()
}

fn expect_client(e: ClientError, code: ErrorCode) {
    match &e {
        ClientError::Api {
            status, code: c, ..
        } => {
            assert_eq!(c.known(), Some(code), "{e}");
            assert_eq!(*status, None, "no HTTP status over zenoh");
        }
        other => panic!("expected {code}, got {other}"),
    }
}

struct Witness {
    remote: ZenohBatch,
    local: LocalBatch,
    rng: Mix,
}

impl Witness {
    fn step(&mut self) {
        let a = self.rng.actions(2 * 3 * 2, 50.0);
        assert_eq!(
            self.remote.step(&a).unwrap(),
            self.local.step(&a).unwrap(),
            "the witness session was disturbed"
        );
    }
}

fn server() -> TestServer {
    start_dual_server_with(
        Limits {
            max_body_bytes: 64 << 10,
            max_sessions: 3,
            max_envs_per_batch: 8,
            ..Limits::default()
        },
        Some("s3cret"),
    )
}

#[test]
fn bad_queries_get_structured_errors_and_do_not_disturb_others() {
    let server = server();
    let sid = server.service.server_id().to_string();
    let session = zenoh_session(&server);
    let client = ZenohClient::connect(
        session.clone(),
        &sid,
        Some("s3cret".into()),
        Duration::from_secs(10),
    )
    .unwrap();
    let mut req = CreateBatch::new(TaskKind::BoxPushing, 2);
    req.seed = 42;
    let mut w = Witness {
        remote: client.create(&req, Format::Safetensors).unwrap(),
        local: LocalBatch::new(req).unwrap(),
        rng: Mix(9),
    };
    w.step();
    let mut victim = client
        .create(
            &CreateBatch::new(TaskKind::Coverage, 1),
            Format::Safetensors,
        )
        .unwrap();
    let step_key = format!("codimad/{sid}/sessions/{}/step", victim.session_id());
    let tok: &[u8] = br#"{"token": "s3cret"}"#;
    let bin = Some(Encoding::APPLICATION_OCTET_STREAM);
    let json = Some(Encoding::APPLICATION_JSON);
    let code = |key: &str, enc: Option<Encoding>, att: Option<&[u8]>, body: Option<&[u8]>| {
        raw(&session, key, enc, att, body)
    };

    // Token: missing, wrong, attachment not JSON.
    let no_token =
        ZenohClient::connect(session.clone(), &sid, None, Duration::from_secs(1)).unwrap_err();
    expect_client(no_token, ErrorCode::Unauthorized);
    assert_eq!(
        code(
            &step_key,
            bin.clone(),
            Some(br#"{"token": "nope"}"#),
            Some(b"")
        ),
        "unauthorized"
    );
    assert_eq!(
        code(&step_key, bin.clone(), Some(b"s3cret"), Some(b"")),
        "bad_request"
    );
    w.step();

    // Malformed bodies and encodings.
    assert_eq!(
        code(&step_key, bin.clone(), Some(tok), Some(b"\x01\x02garbage")),
        "bad_request"
    );
    assert_eq!(
        code(
            &step_key,
            json.clone(),
            Some(tok),
            Some(b"{\"actions\": [1,")
        ),
        "bad_request"
    );
    assert_eq!(
        code(
            &step_key,
            Some(Encoding::TEXT_PLAIN),
            Some(tok),
            Some(b"hi")
        ),
        "unsupported_media_type"
    );
    assert_eq!(
        code(
            &format!("codimad/{sid}/create"),
            json.clone(),
            Some(tok),
            Some(b"{\"task\": 3}")
        ),
        "bad_request"
    );
    assert_eq!(
        code(
            &format!("codimad/{sid}/create"),
            bin.clone(),
            Some(tok),
            Some(b"{}")
        ),
        "unsupported_media_type"
    );
    w.step();

    // Unknown keys and sessions.
    assert_eq!(
        code(&format!("codimad/{sid}/nothing"), None, Some(tok), None),
        "not_found"
    );
    assert_eq!(
        code(
            &format!("codimad/{sid}/sessions/{}/jump", victim.session_id()),
            None,
            Some(tok),
            None
        ),
        "not_found"
    );
    assert_eq!(
        code(
            &format!("codimad/{sid}/sessions/nosuch/step"),
            bin.clone(),
            Some(tok),
            Some(b"")
        ),
        "unknown_session"
    );
    w.step();

    // Shape, NaN, oversize.
    expect_client(
        victim.step(&[0.0; 5]).unwrap_err(),
        ErrorCode::ShapeMismatch,
    );
    let mut nan = [0.0f32; 6];
    nan[1] = f32::NAN;
    expect_client(victim.step(&nan).unwrap_err(), ErrorCode::NonFiniteAction);
    expect_client(
        victim.reset(Some(&[1, 2]), None).unwrap_err(),
        ErrorCode::ShapeMismatch,
    );
    let big = vec![b' '; 100 << 10];
    assert_eq!(
        code(&step_key, json.clone(), Some(tok), Some(&big)),
        "payload_too_large"
    );
    victim.step(&[0.0; 6]).unwrap();
    w.step();

    // Limits and configs.
    let mut bad = CreateBatch::new(TaskKind::Coverage, 1);
    bad.task = "soccer".into();
    expect_client(
        client.create(&bad, Format::Json).unwrap_err(),
        ErrorCode::UnknownTask,
    );
    expect_client(
        client
            .create(&CreateBatch::new(TaskKind::Coverage, 9), Format::Json)
            .unwrap_err(),
        ErrorCode::LimitExceeded,
    );
    let extra = client
        .create(&CreateBatch::new(TaskKind::Coverage, 1), Format::Json)
        .unwrap();
    expect_client(
        client
            .create(&CreateBatch::new(TaskKind::Coverage, 1), Format::Json)
            .unwrap_err(),
        ErrorCode::TooManySessions,
    );
    drop(extra);
    w.step();

    // Step after close.
    victim.close().unwrap();
    expect_client(
        victim.step(&[0.0; 6]).unwrap_err(),
        ErrorCode::SessionClosed,
    );
    expect_client(victim.close().unwrap_err(), ErrorCode::SessionClosed);
    w.step();

    // The queries were counted in the HTTP server's /metrics.
    let metrics = ureq::get(format!("{}/metrics", server.url()))
        .header("Authorization", "Bearer s3cret")
        .call()
        .unwrap()
        .into_body()
        .read_to_string()
        .unwrap();
    for needle in [
        "route=\"zenoh:sessions/{id}/step\",method=\"QUERY\",status=\"200\"",
        "route=\"zenoh:sessions/{id}/step\",method=\"QUERY\",status=\"422\"",
        "route=\"zenoh:create\"",
        "codimad_errors_total{code=\"non_finite_action\"}",
        "codimad_errors_total{code=\"unauthorized\"}",
    ] {
        assert!(metrics.contains(needle), "{needle} not in:\n{metrics}");
    }

    // A server id nobody serves: a transport error, not a hang.
    let e = ZenohClient::connect(session, "nobody", None, Duration::from_millis(300)).unwrap_err();
    assert!(matches!(e, ClientError::Transport(_)), "{e}");
}

/// `codimad/*/info` finds every server on the network; tasks come back as
/// over HTTP.
#[test]
fn discovery_and_info() {
    let server = util::start_dual_server();
    let session = zenoh_session(&server);
    let client = util::zenoh_client(&server, None);
    let found = codimad_client::discover(&session, None, Duration::from_secs(2)).unwrap();
    assert_eq!(found.len(), 1, "{found:?}");
    assert_eq!(found[0].server_id, server.service.server_id());
    let http = codimad_client::HttpClient::new(&server.url());
    assert_eq!(client.tasks().unwrap(), http.tasks().unwrap());
    assert_eq!(
        client.info().unwrap().server_id,
        http.info().unwrap().server_id
    );
}

/// A query slower than the request timeout gets `timeout`, as over HTTP.
#[test]
fn slow_queries_time_out() {
    let server = start_dual_server_with(
        Limits {
            request_timeout: Duration::from_nanos(1),
            ..Limits::default()
        },
        None,
    );
    let session = zenoh_session(&server);
    let key = format!("codimad/{}/tasks", server.service.server_id());
    // The first queries may find no route yet: retry on "no reply".
    let t0 = std::time::Instant::now();
    let code = loop {
        let reply = session
            .get(&key)
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap()
            .recv();
        match reply {
            Ok(r) => {
                let e = r.into_result().expect_err("an error reply");
                let v: serde_json::Value = serde_json::from_slice(&e.payload().to_bytes()).unwrap();
                break v["code"].as_str().unwrap().to_string();
            }
            Err(_) if t0.elapsed() < Duration::from_secs(10) => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(_) => panic!("no reply within 10 s"),
        }
    };
    assert_eq!(code, "timeout");
}
