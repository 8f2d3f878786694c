//! Every bad request gets a structured error (`{code, message}`, with the
//! documented HTTP status over HTTP), the typed client error carries it, and
//! the server keeps serving another session, whose trajectory stays exactly
//! that of an undisturbed in-process batch.
//!
//! One table of raw requests ([`ROWS`]) and one list of typed-client calls
//! ([`typed_calls`]) run over both transports: [`Http`] and [`Zenoh`] only
//! say how a [`Raw`] request goes on their wire.
//!
//! # Layout
//! - [`Raw`], [`Target`], [`Enc`], [`Tok`]: a transport-neutral request.
//! - [`Wire`]: one transport under test ([`Http`], [`Zenoh`]).
//! - [`ROWS`]: the table of (request, expected code).
//! - [`run_all`]: the table, the typed calls and the metrics, on one wire.

mod util;

use std::time::Duration;

use codimad_client::{
    ClientError, ClientResult, EnvBatch, Format, HttpBatch, HttpClient, LocalBatch, ZenohBatch,
    ZenohClient,
};
use codimad_server::{CreateBatch, ErrorCode, Limits};
use codimad_sim::{AutoresetMode, TaskKind};
use util::{start_dual_server_with, zenoh_session, Mix, TestServer};
use zenoh::bytes::Encoding;
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

const TOKEN: &str = "s3cret";

/// Where a raw request goes.
#[derive(Clone, Copy, Debug)]
enum Target {
    Info,
    Create,
    /// The step of the victim session.
    Step,
    /// The reset of the victim session.
    Reset,
    /// An operation no session has.
    Jump,
    /// The step of a session that does not exist.
    StepOfNobody,
    /// A route or key nobody serves.
    Nothing,
    /// `PUT /v1/sessions` (HTTP only: zenoh queries have no method).
    PutSessions,
}

/// The body's declared encoding.
#[derive(Clone, Copy, Debug)]
enum Enc {
    None,
    Bin,
    Json,
    Text,
}

/// The credentials sent along.
#[derive(Clone, Copy, Debug)]
enum Tok {
    Good,
    Missing,
    Wrong,
    /// An attachment that is not JSON (zenoh rows only).
    NotJson,
}

/// Which transports a row is for.
#[derive(Clone, Copy, Debug, PartialEq)]
enum On {
    Both,
    Http,
    Zenoh,
}

/// One raw request.
#[derive(Clone, Copy, Debug)]
struct Raw {
    target: Target,
    enc: Enc,
    tok: Tok,
    body: Body,
}

/// Bodies, built on demand (some are large or binary).
#[derive(Clone, Copy, Debug)]
enum Body {
    Empty,
    Bytes(&'static [u8]),
    /// Safetensors actions of the right shape in f64.
    F64Actions,
    /// 100 KiB of spaces, above the 64 KiB limit.
    Oversize,
}

impl Body {
    fn bytes(self) -> Vec<u8> {
        match self {
            Body::Empty => Vec::new(),
            Body::Bytes(b) => b.to_vec(),
            Body::F64Actions => {
                let bytes = vec![0u8; 3 * 2 * 8];
                let t = safetensors::tensor::TensorView::new(
                    safetensors::Dtype::F64,
                    vec![1, 3, 2],
                    &bytes,
                )
                .unwrap();
                safetensors::serialize([("actions", t)], None).unwrap()
            }
            Body::Oversize => vec![b' '; 100 << 10],
        }
    }
}

/// One row of the table: a request and the code it must get.
struct Row {
    what: &'static str,
    on: On,
    req: Raw,
    code: ErrorCode,
}

const fn row(what: &'static str, on: On, req: Raw, code: ErrorCode) -> Row {
    Row {
        what,
        on,
        req,
        code,
    }
}

const fn raw(target: Target, enc: Enc, tok: Tok, body: Body) -> Raw {
    Raw {
        target,
        enc,
        tok,
        body,
    }
}

use Body::{Bytes, Empty};
use ErrorCode as E;
use On::Both;
use Target::*;

/// Every raw request and its code, on every transport the row names.
#[rustfmt::skip]
const ROWS: &[Row] = &[
    // Credentials.
    row("wrong token", Both, raw(Info, Enc::None, Tok::Wrong, Empty), E::Unauthorized),
    row("no token", Both, raw(Step, Enc::Bin, Tok::Missing, Empty), E::Unauthorized),
    row("token not JSON", On::Zenoh, raw(Step, Enc::Bin, Tok::NotJson, Empty), E::BadRequest),
    // Malformed bodies and encodings.
    row("garbage safetensors", Both, raw(Step, Enc::Bin, Tok::Good, Bytes(b"\x01\x02garbage")), E::BadRequest),
    row("truncated JSON", Both, raw(Step, Enc::Json, Tok::Good, Bytes(b"{\"actions\": [1,")), E::BadRequest),
    row("JSON without actions", Both, raw(Step, Enc::Json, Tok::Good, Bytes(b"{\"act\": []}")), E::BadRequest),
    row("seeds not a list", Both, raw(Reset, Enc::Json, Tok::Good, Bytes(b"{\"seeds\": \"x\"}")), E::BadRequest),
    row("task not a string", Both, raw(Create, Enc::Json, Tok::Good, Bytes(b"{\"task\": 3}")), E::BadRequest),
    row("text body", Both, raw(Step, Enc::Text, Tok::Good, Bytes(b"hello")), E::UnsupportedMediaType),
    row("create in safetensors", Both, raw(Create, Enc::Bin, Tok::Good, Bytes(b"{}")), E::UnsupportedMediaType),
    // Unknown routes, methods and sessions.
    row("unknown route", Both, raw(Nothing, Enc::None, Tok::Good, Empty), E::NotFound),
    row("unknown session op", Both, raw(Jump, Enc::None, Tok::Good, Empty), E::NotFound),
    row("unknown session", Both, raw(StepOfNobody, Enc::Bin, Tok::Good, Empty), E::UnknownSession),
    row("wrong method", On::Http, raw(PutSessions, Enc::Json, Tok::Good, Bytes(b"{}")), E::MethodNotAllowed),
    // Wrong dtype, non-finite and wrong-shape JSON, oversize.
    row("f64 actions", Both, raw(Step, Enc::Bin, Tok::Good, Body::F64Actions), E::WrongDtype),
    row("null action", Both, raw(Step, Enc::Json, Tok::Good, Bytes(b"{\"actions\": [[[0,0],[0,null],[0,0]]]}")), E::NonFiniteAction),
    row("two robots of three", Both, raw(Step, Enc::Json, Tok::Good, Bytes(b"{\"actions\": [[[0,0],[0,0]]]}")), E::ShapeMismatch),
    row("oversize body", Both, raw(Step, Enc::Json, Tok::Good, Body::Oversize), E::PayloadTooLarge),
];

/// A remote batch of either back end.
trait Remote: EnvBatch {
    fn close(&mut self) -> ClientResult<()>;
    fn session_id(&self) -> &str;
}

impl Remote for HttpBatch {
    fn close(&mut self) -> ClientResult<()> {
        HttpBatch::close(self)
    }
    fn session_id(&self) -> &str {
        HttpBatch::session_id(self)
    }
}

impl Remote for ZenohBatch {
    fn close(&mut self) -> ClientResult<()> {
        ZenohBatch::close(self)
    }
    fn session_id(&self) -> &str {
        ZenohBatch::session_id(self)
    }
}

/// One transport under test.
trait Wire {
    /// Which rows apply.
    fn on(&self) -> On;
    /// Sends `req` (about session `sid`) and returns the answer's error code.
    fn send(&self, req: &Raw, sid: &str) -> String;
    /// The typed client's `create`.
    fn create(&self, req: &CreateBatch, format: Format) -> ClientResult<Box<dyn Remote>>;
    /// The HTTP status a typed error carries (`None` over zenoh).
    fn status(&self, code: ErrorCode) -> Option<u16>;
    /// What `/metrics` must show after the run.
    fn metric_lines(&self) -> &'static [&'static str];
}

fn agent() -> ureq::Agent {
    ureq::Agent::new_with_config(
        ureq::Agent::config_builder()
            .http_status_as_error(false)
            .proxy(None)
            .timeout_global(Some(Duration::from_secs(30)))
            .build(),
    )
}

struct Http {
    server: TestServer,
    client: HttpClient,
}

impl Wire for Http {
    fn on(&self) -> On {
        On::Http
    }

    fn send(&self, req: &Raw, sid: &str) -> String {
        let (method, path) = match req.target {
            Info => ("GET", "/v1/info".to_string()),
            Create => ("POST", "/v1/sessions".to_string()),
            Step => ("POST", format!("/v1/sessions/{sid}/step")),
            Reset => ("POST", format!("/v1/sessions/{sid}/reset")),
            Jump => ("POST", format!("/v1/sessions/{sid}/jump")),
            StepOfNobody => ("POST", "/v1/sessions/nosuch/step".to_string()),
            Nothing => ("GET", "/v1/nothing".to_string()),
            PutSessions => ("PUT", "/v1/sessions".to_string()),
        };
        let mut r = ureq::http::Request::builder()
            .method(method)
            .uri(format!("{}{path}", self.server.url()));
        let ct = match req.enc {
            Enc::None => None,
            Enc::Bin => Some("application/octet-stream"),
            Enc::Json => Some("application/json"),
            Enc::Text => Some("text/plain"),
        };
        if let Some(ct) = ct {
            r = r.header("Content-Type", ct);
        }
        let auth = match req.tok {
            Tok::Good => Some(format!("Bearer {TOKEN}")),
            Tok::Wrong => Some("Bearer wrong".to_string()),
            Tok::NotJson => Some(TOKEN.to_string()),
            Tok::Missing => None,
        };
        if let Some(a) = auth {
            r = r.header("Authorization", a);
        }
        let resp = agent().run(r.body(req.body.bytes()).unwrap()).unwrap();
        let status = resp.status().as_u16();
        let bytes = resp.into_body().read_to_vec().unwrap();
        let (code, message) = json_error(&bytes);
        assert!(!message.is_empty());
        if let Some(c) = ErrorCode::parse(&code) {
            assert_eq!(status, c.http_status(), "wrong status for {code}");
        }
        code
    }

    fn create(&self, req: &CreateBatch, format: Format) -> ClientResult<Box<dyn Remote>> {
        Ok(Box::new(self.client.create(req, format)?))
    }

    fn status(&self, code: ErrorCode) -> Option<u16> {
        Some(code.http_status())
    }

    fn metric_lines(&self) -> &'static [&'static str] {
        &[
            "codimad_errors_total{code=\"unauthorized\"}",
            "codimad_errors_total{code=\"shape_mismatch\"}",
            "codimad_errors_total{code=\"payload_too_large\"}",
            "codimad_errors_total{code=\"session_closed\"}",
            "codimad_step_latency_seconds_count",
        ]
    }
}

struct Zenoh {
    session: zenoh::Session,
    client: ZenohClient,
    server_id: String,
}

impl Wire for Zenoh {
    fn on(&self) -> On {
        On::Zenoh
    }

    fn send(&self, req: &Raw, sid: &str) -> String {
        let s = &self.server_id;
        let key = match req.target {
            Info => format!("codimad/{s}/info"),
            Create => format!("codimad/{s}/create"),
            Step => format!("codimad/{s}/sessions/{sid}/step"),
            Reset => format!("codimad/{s}/sessions/{sid}/reset"),
            Jump => format!("codimad/{s}/sessions/{sid}/jump"),
            StepOfNobody => format!("codimad/{s}/sessions/nosuch/step"),
            Nothing => format!("codimad/{s}/nothing"),
            PutSessions => unreachable!("an HTTP-only row"),
        };
        let mut get = self
            .session
            .get(&key)
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(30));
        let body = req.body.bytes();
        if !body.is_empty() {
            get = get.payload(body);
        }
        let enc = match req.enc {
            Enc::None => None,
            Enc::Bin => Some(Encoding::APPLICATION_OCTET_STREAM),
            Enc::Json => Some(Encoding::APPLICATION_JSON),
            Enc::Text => Some(Encoding::TEXT_PLAIN),
        };
        if let Some(e) = enc {
            get = get.encoding(e);
        }
        let att: Option<Vec<u8>> = match req.tok {
            Tok::Good => Some(format!("{{\"token\": \"{TOKEN}\"}}").into_bytes()),
            Tok::Wrong => Some(br#"{"token": "nope"}"#.to_vec()),
            Tok::NotJson => Some(TOKEN.as_bytes().to_vec()),
            Tok::Missing => None,
        };
        if let Some(a) = att {
            get = get.attachment(a);
        }
        let reply = get.wait().unwrap().recv().expect("a reply");
        let err = reply.into_result().expect_err("an error reply");
        assert_eq!(*err.encoding(), Encoding::APPLICATION_JSON);
        let (code, message) = json_error(&err.payload().to_bytes());
        assert!(!message.is_empty());
        code
    }

    fn create(&self, req: &CreateBatch, format: Format) -> ClientResult<Box<dyn Remote>> {
        Ok(Box::new(self.client.create(req, format)?))
    }

    fn status(&self, _code: ErrorCode) -> Option<u16> {
        None
    }

    fn metric_lines(&self) -> &'static [&'static str] {
        &[
            "route=\"zenoh:sessions/{id}/step\",method=\"QUERY\",status=\"200\"",
            "route=\"zenoh:sessions/{id}/step\",method=\"QUERY\",status=\"422\"",
            "route=\"zenoh:create\"",
            "codimad_errors_total{code=\"non_finite_action\"}",
            "codimad_errors_total{code=\"unauthorized\"}",
            "codimad_errors_total{code=\"session_closed\"}",
        ]
    }
}

/// The `(code, message)` of a JSON error body.
fn json_error(bytes: &[u8]) -> (String, String) {
    let v: serde_json::Value = serde_json::from_slice(bytes)
        .unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(bytes)));
    let code = v["code"].as_str().unwrap_or_default().to_string();
    (code, v["message"].as_str().unwrap_or_default().to_string())
}

/// A session stepped between the bad requests, checked against a local twin.
struct Witness {
    remote: Box<dyn Remote>,
    local: LocalBatch,
    rng: Mix,
}

impl Witness {
    fn new(wire: &dyn Wire) -> Self {
        let mut req = CreateBatch::new(TaskKind::BoxPushing, 2);
        req.seed = 42;
        Self {
            remote: wire.create(&req, Format::Safetensors).unwrap(),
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

/// Asserts that a typed call failed with `code` (and the wire's status).
fn expect<T>(wire: &dyn Wire, what: &str, got: ClientResult<T>, code: ErrorCode) {
    match got {
        Err(ClientError::Api {
            status, code: c, ..
        }) => {
            assert_eq!(c.known(), Some(code), "{what}: got {c}");
            assert_eq!(status, wire.status(code), "{what}: status");
        }
        Err(other) => panic!("{what}: expected {code}, got {other}"),
        Ok(_) => panic!("{what}: expected {code}, got success"),
    }
}

/// The typed client's refusals: shapes, non-finite actions, limits,
/// configs, `needs_reset`, and calls after close.
fn typed_calls(wire: &dyn Wire, victim: &mut dyn Remote, w: &mut Witness) {
    expect(wire, "5 actions", victim.step(&[0.0; 5]), E::ShapeMismatch);
    let mut nan = vec![0.0f32; 6];
    nan[3] = f32::NAN;
    expect(wire, "NaN", victim.step(&nan), E::NonFiniteAction);
    nan[3] = f32::INFINITY;
    expect(wire, "inf", victim.step(&nan), E::NonFiniteAction);
    let r = victim.reset(Some(&[1, 2]), None);
    expect(wire, "two seeds", r, E::ShapeMismatch);
    let r = victim.reset(None, Some(&[true, true]));
    expect(wire, "two flags", r, E::ShapeMismatch);
    // The refused requests changed nothing: the victim still works.
    victim.step(&[0.0; 6]).unwrap();
    w.step();

    let mut bad = CreateBatch::new(TaskKind::Coverage, 1);
    bad.config = serde_json::json!({"common": {"n_robtos": 2}});
    expect(
        wire,
        "typo",
        wire.create(&bad, Format::Json),
        E::InvalidConfig,
    );
    bad.config = serde_json::json!({"common": {"dt": -1.0}});
    expect(
        wire,
        "dt",
        wire.create(&bad, Format::Json),
        E::InvalidConfig,
    );
    let mut bad = CreateBatch::new(TaskKind::Coverage, 1);
    bad.task = "soccer".into();
    expect(
        wire,
        "soccer",
        wire.create(&bad, Format::Json),
        E::UnknownTask,
    );
    let too_big = CreateBatch::new(TaskKind::Coverage, 9);
    let r = wire.create(&too_big, Format::Json);
    expect(wire, "9 envs", r, E::LimitExceeded);
    let small = CreateBatch::new(TaskKind::Coverage, 1);
    let mut extra = Vec::new();
    while extra.len() < 2 {
        extra.push(wire.create(&small, Format::Json).unwrap());
    }
    let r = wire.create(&small, Format::Json);
    expect(wire, "5th session", r, E::TooManySessions);
    drop(extra);
    wire.create(&small, Format::Json).unwrap().close().unwrap();
    w.step();

    // needs_reset with autoreset disabled, then a masked reset fixes it.
    let mut req = CreateBatch::new(TaskKind::Coverage, 1);
    req.autoreset = AutoresetMode::Disabled;
    req.config = serde_json::json!({"common": {"horizon": 3}});
    let mut d = wire.create(&req, Format::Json).unwrap();
    for _ in 0..3 {
        d.step(&[0.0; 6]).unwrap();
    }
    expect(wire, "past the end", d.step(&[0.0; 6]), E::NeedsReset);
    d.reset(None, Some(&[true])).unwrap();
    d.step(&[0.0; 6]).unwrap();
    d.close().unwrap();
    w.step();

    victim.close().unwrap();
    expect(
        wire,
        "step closed",
        victim.step(&[0.0; 6]),
        E::SessionClosed,
    );
    let r = victim.reset(None, None);
    expect(wire, "reset closed", r, E::SessionClosed);
    expect(wire, "close closed", victim.close(), E::SessionClosed);
    w.step();
}

/// The table, the typed calls and the metrics, over one wire of `server`.
fn run_all(server: &TestServer, wire: &dyn Wire) {
    let mut w = Witness::new(wire);
    w.step();
    let mut victim = wire
        .create(
            &CreateBatch::new(TaskKind::Coverage, 1),
            Format::Safetensors,
        )
        .unwrap();
    let sid = victim.session_id().to_string();
    for (i, r) in ROWS.iter().enumerate() {
        if r.on != Both && r.on != wire.on() {
            continue;
        }
        let got = wire.send(&r.req, &sid);
        assert_eq!(got, r.code.as_str(), "row {i} ({}): {:?}", r.what, r.req);
        if i % 4 == 3 {
            w.step();
        }
    }
    w.step();
    typed_calls(wire, victim.as_mut(), &mut w);

    let metrics = agent()
        .get(format!("{}/metrics", server.url()))
        .header("Authorization", format!("Bearer {TOKEN}"))
        .call()
        .unwrap()
        .into_body()
        .read_to_string()
        .unwrap();
    for line in wire.metric_lines() {
        assert!(metrics.contains(line), "{line} not in:\n{metrics}");
    }
    // Only the witness is left open.
    assert!(metrics.contains("codimad_sessions 1\n"), "{metrics}");
}

fn server() -> TestServer {
    start_dual_server_with(
        Limits {
            max_body_bytes: 64 << 10,
            max_sessions: 4,
            max_envs_per_batch: 8,
            ..Limits::default()
        },
        Some(TOKEN),
    )
}

#[test]
fn bad_http_requests_get_structured_errors_and_do_not_disturb_others() {
    let server = server();
    let client = HttpClient::new(&server.url()).with_token(Some(TOKEN.into()));
    let no_token = HttpClient::new(&server.url());
    assert!(no_token.healthy(), "/healthz needs no token");
    expect_unauthorized(no_token.info().map(|_| ()), Some(401));
    let wire = Http { server, client };
    run_all(&wire.server, &wire);
}

#[test]
fn bad_zenoh_queries_get_structured_errors_and_do_not_disturb_others() {
    let server = server();
    let server_id = server.service.server_id().to_string();
    let session = zenoh_session(&server);
    let no_token = ZenohClient::connect(session.clone(), &server_id, None, Duration::from_secs(1));
    expect_unauthorized(no_token.map(|_| ()), None);
    let client = ZenohClient::connect(
        session.clone(),
        &server_id,
        Some(TOKEN.into()),
        Duration::from_secs(10),
    )
    .unwrap();
    let wire = Zenoh {
        session: session.clone(),
        client,
        server_id,
    };
    run_all(&server, &wire);
    // A server id nobody serves: a transport error, not a hang.
    let e = ZenohClient::connect(session, "nobody", None, Duration::from_millis(300)).unwrap_err();
    assert!(matches!(e, ClientError::Transport(_)), "{e}");
}

fn expect_unauthorized(got: ClientResult<()>, status: Option<u16>) {
    match got {
        Err(ClientError::Api {
            status: s, code, ..
        }) => {
            assert_eq!(code.known(), Some(E::Unauthorized));
            assert_eq!(s, status);
        }
        other => panic!("expected unauthorized, got {other:?}"),
    }
}

#[test]
fn idle_sessions_are_evicted_by_the_server() {
    let server = util::start_server_with(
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
    let r = b.step(&[0.0; 6]);
    assert!(
        matches!(&r, Err(e) if e.is(E::SessionClosed)),
        "{:?}",
        r.err()
    );
    assert_eq!(server.service.session_count(), 0);
}
