//! Every bad request gets a structured error (`{code, message}` with the
//! documented HTTP status), the typed client error carries it, and the
//! server keeps serving another session, whose trajectory stays exactly
//! that of an undisturbed in-process batch.

mod util;

use std::time::Duration;

use codimad_client::{ClientError, EnvBatch, Format, HttpBatch, HttpClient, LocalBatch};
use codimad_server::{CreateBatch, ErrorCode, Limits};
use codimad_sim::{AutoresetMode, TaskKind};
use util::{start_server_with, Mix, TestServer};

fn agent() -> ureq::Agent {
    ureq::Agent::new_with_config(
        ureq::Agent::config_builder()
            .http_status_as_error(false)
            .proxy(None)
            .timeout_global(Some(Duration::from_secs(30)))
            .build(),
    )
}

/// Sends a raw request and returns (status, code) of the JSON error body.
fn raw(
    server: &TestServer,
    method: &str,
    path: &str,
    content_type: Option<&str>,
    token: Option<&str>,
    body: &[u8],
) -> (u16, String) {
    let url = format!("{}{path}", server.url());
    let a = agent();
    let mut req = ureq::http::Request::builder().method(method).uri(url);
    if let Some(ct) = content_type {
        req = req.header("Content-Type", ct);
    }
    if let Some(t) = token {
        req = req.header("Authorization", format!("Bearer {t}"));
    }
    let resp = a.run(req.body(body.to_vec()).unwrap()).unwrap();
    let status = resp.status().as_u16();
    let bytes = resp.into_body().read_to_vec().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&bytes).unwrap_or_else(|_| {
        panic!(
            "{method} {path}: not JSON: {}",
            String::from_utf8_lossy(&bytes)
        )
    });
    assert!(v["message"].is_string(), "{v}");
    (status, v["code"].as_str().unwrap_or("").to_string())
}

fn expect(got: (u16, String), code: ErrorCode) {
    assert_eq!(got.1, code.as_str(), "wrong code (status {})", got.0);
    assert_eq!(got.0, code.http_status(), "wrong status for {}", got.1);
}

fn expect_client(e: ClientError, code: ErrorCode) {
    match &e {
        ClientError::Api {
            status, code: c, ..
        } => {
            assert_eq!(c.known(), Some(code), "{e}");
            assert_eq!(*status, Some(code.http_status()), "{e}");
        }
        other => panic!("expected {code}, got {other}"),
    }
}

/// A session stepped between the bad requests, checked against a local twin.
struct Witness {
    remote: HttpBatch,
    local: LocalBatch,
    rng: Mix,
}

impl Witness {
    fn new(client: &HttpClient) -> Self {
        let mut req = CreateBatch::new(TaskKind::BoxPushing, 2);
        req.seed = 42;
        Self {
            remote: client.create(&req, Format::Safetensors).unwrap(),
            local: LocalBatch::new(req).unwrap(),
            rng: Mix(9),
        }
    }

    fn step(&mut self) {
        let a = self.rng.actions(2 * 3 * 2, 50.0);
        let r = self.remote.step(&a).unwrap();
        let l = self.local.step(&a).unwrap();
        assert_eq!(r, l, "the witness session was disturbed");
    }
}

#[test]
fn bad_requests_get_structured_errors_and_do_not_disturb_others() {
    let token = "s3cret";
    let server = start_server_with(
        Limits {
            max_body_bytes: 64 << 10,
            max_sessions: 4,
            max_envs_per_batch: 8,
            ..Limits::default()
        },
        Some(token),
    );
    let client = HttpClient::new(&server.url()).with_token(Some(token.into()));
    let mut w = Witness::new(&client);
    w.step();

    let mut victim = client
        .create(
            &CreateBatch::new(TaskKind::Coverage, 1),
            Format::Safetensors,
        )
        .unwrap();
    let id = victim.session_id().to_string();
    let step_path = format!("/v1/sessions/{id}/step");
    let reset_path = format!("/v1/sessions/{id}/reset");
    let tok = Some(token);
    let bin = Some("application/octet-stream");
    let json = Some("application/json");

    // Bad token, missing token; /healthz needs none.
    expect(
        raw(&server, "GET", "/v1/info", None, Some("wrong"), b""),
        ErrorCode::Unauthorized,
    );
    expect(
        raw(&server, "POST", &step_path, bin, None, b""),
        ErrorCode::Unauthorized,
    );
    let no_token = HttpClient::new(&server.url());
    assert!(no_token.healthy());
    expect_client(no_token.info().unwrap_err(), ErrorCode::Unauthorized);
    w.step();

    // Malformed bodies.
    expect(
        raw(&server, "POST", &step_path, bin, tok, b"\x01\x02garbage"),
        ErrorCode::BadRequest,
    );
    expect(
        raw(&server, "POST", &step_path, json, tok, b"{\"actions\": [1,"),
        ErrorCode::BadRequest,
    );
    expect(
        raw(&server, "POST", &step_path, json, tok, b"{\"act\": []}"),
        ErrorCode::BadRequest,
    );
    expect(
        raw(
            &server,
            "POST",
            &reset_path,
            json,
            tok,
            b"{\"seeds\": \"x\"}",
        ),
        ErrorCode::BadRequest,
    );
    expect(
        raw(&server, "POST", "/v1/sessions", json, tok, b"{\"task\": 3}"),
        ErrorCode::BadRequest,
    );
    expect(
        raw(
            &server,
            "POST",
            &step_path,
            Some("text/plain"),
            tok,
            b"hello",
        ),
        ErrorCode::UnsupportedMediaType,
    );
    w.step();

    // Unknown routes, methods and sessions.
    expect(
        raw(&server, "GET", "/v1/nothing", None, tok, b""),
        ErrorCode::NotFound,
    );
    expect(
        raw(&server, "PUT", "/v1/sessions", json, tok, b"{}"),
        ErrorCode::MethodNotAllowed,
    );
    expect(
        raw(&server, "POST", "/v1/sessions/nosuch/step", bin, tok, b""),
        ErrorCode::UnknownSession,
    );
    w.step();

    // Wrong shape, wrong dtype, NaN, infinities (binary and JSON).
    expect_client(
        victim.step(&[0.0; 5]).unwrap_err(),
        ErrorCode::ShapeMismatch,
    );
    let f64_actions = {
        let bytes = vec![0u8; 3 * 2 * 8];
        let t =
            safetensors::tensor::TensorView::new(safetensors::Dtype::F64, vec![1, 3, 2], &bytes)
                .unwrap();
        safetensors::serialize([("actions", t)], None).unwrap()
    };
    expect(
        raw(&server, "POST", &step_path, bin, tok, &f64_actions),
        ErrorCode::WrongDtype,
    );
    let mut nan = vec![0.0f32; 6];
    nan[3] = f32::NAN;
    expect_client(victim.step(&nan).unwrap_err(), ErrorCode::NonFiniteAction);
    nan[3] = f32::INFINITY;
    expect_client(victim.step(&nan).unwrap_err(), ErrorCode::NonFiniteAction);
    expect(
        raw(
            &server,
            "POST",
            &step_path,
            json,
            tok,
            b"{\"actions\": [[[0,0],[0,null],[0,0]]]}",
        ),
        ErrorCode::NonFiniteAction,
    );
    expect(
        raw(
            &server,
            "POST",
            &step_path,
            json,
            tok,
            b"{\"actions\": [[[0,0],[0,0]]]}",
        ),
        ErrorCode::ShapeMismatch,
    );
    // Wrong seeds and mask lengths.
    expect_client(
        victim.reset(Some(&[1, 2]), None).unwrap_err(),
        ErrorCode::ShapeMismatch,
    );
    expect_client(
        victim.reset(None, Some(&[true, true])).unwrap_err(),
        ErrorCode::ShapeMismatch,
    );
    // The refused requests changed nothing: the victim still works.
    victim.step(&[0.0; 6]).unwrap();
    w.step();

    // Oversize body.
    let big = vec![b' '; 100 << 10];
    expect(
        raw(&server, "POST", &step_path, json, tok, &big),
        ErrorCode::PayloadTooLarge,
    );
    w.step();

    // Invalid configs and limits.
    let mut bad = CreateBatch::new(TaskKind::Coverage, 1);
    bad.config = serde_json::json!({"common": {"n_robtos": 2}});
    expect_client(
        client.create(&bad, Format::Json).unwrap_err(),
        ErrorCode::InvalidConfig,
    );
    bad.config = serde_json::json!({"common": {"dt": -1.0}});
    expect_client(
        client.create(&bad, Format::Json).unwrap_err(),
        ErrorCode::InvalidConfig,
    );
    let mut bad = CreateBatch::new(TaskKind::Coverage, 1);
    bad.task = "soccer".into();
    expect_client(
        client.create(&bad, Format::Json).unwrap_err(),
        ErrorCode::UnknownTask,
    );
    let too_big = CreateBatch::new(TaskKind::Coverage, 9);
    expect_client(
        client.create(&too_big, Format::Json).unwrap_err(),
        ErrorCode::LimitExceeded,
    );
    let mut extra = Vec::new();
    let small = CreateBatch::new(TaskKind::Coverage, 1);
    while extra.len() < 2 {
        extra.push(client.create(&small, Format::Json).unwrap());
    }
    expect_client(
        client.create(&small, Format::Json).unwrap_err(),
        ErrorCode::TooManySessions,
    );
    drop(extra);
    client
        .create(&small, Format::Json)
        .unwrap()
        .close()
        .unwrap();
    w.step();

    // needs_reset with autoreset disabled, then a masked reset fixes it.
    let mut req = CreateBatch::new(TaskKind::Coverage, 1);
    req.autoreset = AutoresetMode::Disabled;
    req.config = serde_json::json!({"common": {"horizon": 3}});
    let mut d = client.create(&req, Format::Json).unwrap();
    for _ in 0..3 {
        d.step(&[0.0; 6]).unwrap();
    }
    expect_client(d.step(&[0.0; 6]).unwrap_err(), ErrorCode::NeedsReset);
    d.reset(None, Some(&[true])).unwrap();
    d.step(&[0.0; 6]).unwrap();
    d.close().unwrap();
    w.step();

    // Step after close.
    victim.close().unwrap();
    expect_client(
        victim.step(&[0.0; 6]).unwrap_err(),
        ErrorCode::SessionClosed,
    );
    expect_client(
        victim.reset(None, None).unwrap_err(),
        ErrorCode::SessionClosed,
    );
    expect_client(victim.close().unwrap_err(), ErrorCode::SessionClosed);
    w.step();

    // The errors were counted.
    let metrics = agent()
        .get(format!("{}/metrics", server.url()))
        .header("Authorization", format!("Bearer {token}"))
        .call()
        .unwrap()
        .into_body()
        .read_to_string()
        .unwrap();
    for code in [
        "unauthorized",
        "shape_mismatch",
        "payload_too_large",
        "session_closed",
    ] {
        assert!(
            metrics.contains(&format!("codimad_errors_total{{code=\"{code}\"}}")),
            "{code} not counted:\n{metrics}"
        );
    }
    assert!(metrics.contains("codimad_step_latency_seconds_count"));
    assert!(metrics.contains("codimad_sessions 1\n"), "{metrics}");
}

#[test]
fn idle_sessions_are_evicted_by_the_server() {
    let server = start_server_with(
        Limits {
            idle_ttl: Duration::from_millis(200),
            ..Limits::default()
        },
        None,
    );
    let client = HttpClient::new(&server.url());
    let mut b = client
        .create(
            &CreateBatch::new(TaskKind::Coverage, 1),
            Format::Safetensors,
        )
        .unwrap();
    b.step(&[0.0; 6]).unwrap();
    std::thread::sleep(Duration::from_millis(800));
    expect_client(b.step(&[0.0; 6]).unwrap_err(), ErrorCode::SessionClosed);
    assert_eq!(server.service.session_count(), 0);
}
