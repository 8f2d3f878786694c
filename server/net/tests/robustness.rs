//! Property tests: random bytes and well-formed-but-wrong requests never
//! make the codec or the service panic, every refusal is a structured
//! error with its documented status, and decode(encode(x)) == x.

use axum::body::Body;
use axum::http::Request;
use codimad_server::codec::{self, Format};
use codimad_server::http::{app, AppState};
use codimad_server::{ErrorCode, Limits, ObsEncoding, Observation, Service, StepOutput, Tensor};
use codimad_sim::{EpisodeInfo, View};
use http_body_util::BodyExt;
use proptest::prelude::*;
use safetensors::Dtype;
use tower::ServiceExt;

fn formats() -> impl Strategy<Value = Format> {
    prop_oneof![Just(Format::Safetensors), Just(Format::Json)]
}

fn dtypes() -> impl Strategy<Value = Dtype> {
    prop_oneof![
        Just(Dtype::F32),
        Just(Dtype::F64),
        Just(Dtype::U8),
        Just(Dtype::BOOL),
        Just(Dtype::U32),
        Just(Dtype::U64),
        Just(Dtype::I64),
        Just(Dtype::F16),
    ]
}

/// A valid safetensors file with one tensor of any name, dtype and shape.
fn safetensors_file() -> impl Strategy<Value = Vec<u8>> {
    (
        prop_oneof![
            Just("actions".to_string()),
            Just("seeds".to_string()),
            Just("mask".to_string()),
            Just("reward".to_string()),
            "[a-z_]{1,12}",
        ],
        dtypes(),
        prop::collection::vec(0usize..5, 0..5),
        any::<u64>(),
    )
        .prop_map(|(name, dtype, shape, fill)| {
            let n: usize = shape.iter().product();
            let bytes_len = (n * dtype.bitsize()).div_ceil(8);
            let bytes: Vec<u8> = (0..bytes_len)
                .map(|i| (fill.rotate_left(i as u32 % 64) & 0xff) as u8)
                .collect();
            let t = safetensors::tensor::TensorView::new(dtype, shape, &bytes).unwrap();
            safetensors::serialize([(name, t)], None).unwrap()
        })
}

/// JSON values that are almost a request.
fn json_body() -> impl Strategy<Value = Vec<u8>> {
    let leaf = prop_oneof![
        Just(serde_json::Value::Null),
        any::<bool>().prop_map(serde_json::Value::from),
        any::<i64>().prop_map(serde_json::Value::from),
        (-1e40f64..1e40).prop_map(serde_json::Value::from),
        "[a-z]{0,6}".prop_map(serde_json::Value::from),
    ];
    let value = leaf.prop_recursive(3, 24, 4, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(serde_json::Value::Array),
            prop::collection::btree_map(
                prop_oneof![
                    Just("actions".to_string()),
                    Just("seeds".to_string()),
                    Just("mask".to_string()),
                    Just("task".to_string()),
                    Just("num_envs".to_string()),
                    Just("config".to_string()),
                    "[a-z]{1,5}",
                ],
                inner,
                0..4
            )
            .prop_map(|m| serde_json::Value::Object(m.into_iter().collect())),
        ]
    });
    value.prop_map(|v| serde_json::to_vec(&v).unwrap())
}

fn any_body() -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        prop::collection::vec(any::<u8>(), 0..256),
        safetensors_file(),
        json_body(),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn decoders_never_panic(body in any_body(), fmt in formats(), m in 0usize..4, n in 0usize..4) {
        if let Ok(a) = codec::decode_step_request(fmt, &body, m, n) {
            prop_assert_eq!(a.len(), m * n * 2);
        }
        let _ = codec::decode_reset_request(fmt, &body);
        let _ = codec::decode_step_response(fmt, &body);
        let _ = codec::decode_reset_response(fmt, &body);
    }
}

fn finite_f32() -> impl Strategy<Value = f32> {
    any::<u32>()
        .prop_map(f32::from_bits)
        .prop_filter("finite", |x| x.is_finite())
}

fn step_output() -> impl Strategy<Value = StepOutput> {
    (1usize..4, 1usize..3).prop_flat_map(|(m, s)| {
        let info = prop::option::of(
            (
                finite_f32(),
                any::<bool>(),
                any::<u32>(),
                any::<u32>(),
                finite_f32(),
                any::<bool>(),
            )
                .prop_map(
                    |(metric, success, collisions, length, episode_return, terminated)| {
                        EpisodeInfo {
                            metric,
                            success,
                            collisions,
                            length,
                            episode_return,
                            terminated,
                        }
                    },
                ),
        );
        (
            prop::collection::vec(finite_f32(), m * s),
            prop::collection::vec(finite_f32(), m),
            prop::collection::vec(any::<bool>(), m),
            prop::collection::vec(any::<bool>(), m),
            prop::collection::vec(any::<u32>(), m),
            prop::collection::vec(info, m),
            any::<bool>(),
        )
            .prop_map(
                move |(
                    state,
                    reward,
                    terminated,
                    truncated,
                    collisions,
                    final_info,
                    with_final,
                )| {
                    let obs = Observation {
                        views: vec![(
                            View::State,
                            Tensor {
                                shape: vec![m, s],
                                data: state,
                            },
                        )],
                    };
                    StepOutput {
                        final_obs: if with_final {
                            obs.clone()
                        } else {
                            Observation::default()
                        },
                        obs,
                        reward,
                        terminated,
                        truncated,
                        collisions,
                        final_info,
                    }
                },
            )
    })
}

fn bits(o: &StepOutput) -> Vec<u32> {
    let mut v: Vec<u32> = Vec::new();
    for (_, t) in o.obs.views.iter().chain(o.final_obs.views.iter()) {
        v.extend(t.data.iter().map(|x| x.to_bits()));
    }
    v.extend(o.reward.iter().map(|x| x.to_bits()));
    for i in o.final_info.iter().flatten() {
        v.push(i.metric.to_bits());
        v.push(i.episode_return.to_bits());
    }
    v
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Every f32 bit pattern (finite) survives both encodings exactly.
    #[test]
    fn step_output_round_trips_bitwise(o in step_output(), fmt in formats()) {
        for enc in [ObsEncoding::F32, ObsEncoding::Packed] {
            let bytes = codec::encode_step_output(&o, fmt, enc).unwrap();
            let back = codec::decode_step_response(fmt, &bytes).unwrap();
            prop_assert_eq!(bits(&back), bits(&o));
            prop_assert_eq!(&back, &o);
            let bytes = codec::encode_observation(&o.obs, fmt, enc).unwrap();
            prop_assert_eq!(&codec::decode_reset_response(fmt, &bytes).unwrap(), &o.obs);
        }
    }
}

struct Fixture {
    rt: tokio::runtime::Runtime,
    app: axum::Router,
    id: String,
}

impl Fixture {
    fn new() -> Self {
        let service = Service::new(Limits {
            max_envs_per_batch: 4,
            max_sessions: 8,
            max_body_bytes: 4096,
            ..Limits::default()
        });
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let app = app(AppState::new(service));
        let mut f = Fixture {
            rt,
            app,
            id: String::new(),
        };
        let (status, body) = f.call(
            "POST",
            "/v1/sessions",
            Some("application/json"),
            br#"{"task": "coverage", "num_envs": 2, "n_robots": 2}"#.to_vec(),
        );
        assert_eq!(status, 201);
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        f.id = v["session_id"].as_str().unwrap().to_string();
        f
    }

    fn call(&self, method: &str, uri: &str, ct: Option<&str>, body: Vec<u8>) -> (u16, Vec<u8>) {
        let mut req = Request::builder().method(method).uri(uri);
        if let Some(ct) = ct {
            req = req.header("content-type", ct);
        }
        let req = req.body(Body::from(body)).unwrap();
        self.rt.block_on(async {
            let resp = self.app.clone().oneshot(req).await.unwrap();
            let status = resp.status().as_u16();
            let bytes = resp
                .into_body()
                .collect()
                .await
                .unwrap()
                .to_bytes()
                .to_vec();
            (status, bytes)
        })
    }

    fn valid_step(&self) -> u16 {
        let body = codec::encode_step_request(Format::Json, &[1.0; 8], 2, 2).unwrap();
        self.call(
            "POST",
            &format!("/v1/sessions/{}/step", self.id),
            Some("application/json"),
            body,
        )
        .0
    }
}

/// Checks an answer: success, or a JSON error whose status matches its code.
fn check_answer(status: u16, body: &[u8]) -> Result<(), TestCaseError> {
    if status < 400 {
        return Ok(());
    }
    let e: codimad_server::ApiError = serde_json::from_slice(body)
        .map_err(|_| TestCaseError::fail(format!("status {status} without a JSON error body")))?;
    prop_assert_eq!(e.code.http_status(), status, "{}", e.message);
    prop_assert_ne!(e.code, ErrorCode::Internal, "internal error: {}", e.message);
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn service_answers_every_request_with_success_or_a_structured_error(
        route in 0usize..6,
        known_id in any::<bool>(),
        ct in prop_oneof![
            Just(None),
            Just(Some("application/json")),
            Just(Some("application/octet-stream")),
            Just(Some("text/plain")),
        ],
        body in any_body(),
    ) {
        thread_local! {
            static FIX: Fixture = Fixture::new();
        }
        FIX.with(|f| {
            let id = if known_id { f.id.clone() } else { "bogus".to_string() };
            let (method, uri) = match route {
                0 => ("POST", format!("/v1/sessions/{id}/step")),
                1 => ("POST", format!("/v1/sessions/{id}/reset")),
                2 => ("POST", "/v1/sessions".to_string()),
                3 => ("GET", format!("/v1/sessions/{id}")),
                4 => ("PATCH", format!("/v1/sessions/{id}/step")),
                _ => ("POST", format!("/v1/{id}")),
            };
            let (status, answer) = f.call(method, &uri, ct, body);
            check_answer(status, &answer)?;
            if route == 2 && status == 201 {
                // Don't fill the server: close what a random body created.
                let v: serde_json::Value = serde_json::from_slice(&answer).unwrap();
                let new_id = v["session_id"].as_str().unwrap();
                let (s, _) = f.call("DELETE", &format!("/v1/sessions/{new_id}"), None, vec![]);
                prop_assert_eq!(s, 204);
            }
            // The fixture session still works.
            prop_assert_eq!(f.valid_step(), 200);
            Ok(())
        })?;
    }

    #[test]
    fn random_create_requests_never_break_the_server(
        task in prop_oneof![Just("coverage"), Just("pursuit"), Just("box"), Just("soccer")],
        num_envs in 0usize..5,
        n_robots in prop::option::of(0usize..10),
        key in prop_oneof![
            // Half the requests override nothing, so that many succeed.
            12 => Just(("common", "horizon")),
            1 => Just(("common", "n_robots")),
            1 => Just(("common", "dt")),
            1 => Just(("common", "arena_size")),
            1 => Just(("common", "max_speed")),
            1 => Just(("common", "obstacles_max")),
            1 => Just(("common", "lidar_range")),
            1 => Just(("task", "cell_size")),
            1 => Just(("task", "capture_radius")),
            1 => Just(("task", "box_half")),
            1 => Just(("task", "kind")),
            1 => Just(("common", "bogus")),
        ],
        value in prop_oneof![
            (-1e6f64..1e6).prop_map(serde_json::Value::from),
            (1i64..300).prop_map(serde_json::Value::from),
            (0i64..20).prop_map(serde_json::Value::from),
            Just(serde_json::json!("x")),
            Just(serde_json::Value::Null),
        ],
        views in prop::collection::vec(
            prop_oneof![
                4 => Just("student"),
                4 => Just("state"),
                4 => Just("oracle_local"),
                4 => Just("oracle_global"),
                1 => Just("nope"),
            ],
            0..3,
        ),
    ) {
        thread_local! {
            static FIX: Fixture = Fixture::new();
        }
        FIX.with(|f| {
            let mut cfg = serde_json::json!({});
            cfg[key.0][key.1] = value;
            let req = serde_json::json!({
                "task": task, "num_envs": num_envs, "n_robots": n_robots,
                "config": cfg, "views": views,
            });
            let (status, answer) = f.call(
                "POST", "/v1/sessions", Some("application/json"), serde_json::to_vec(&req).unwrap(),
            );
            check_answer(status, &answer)?;
            if status == 201 {
                let v: serde_json::Value = serde_json::from_slice(&answer).unwrap();
                let new_id = v["session_id"].as_str().unwrap().to_string();
                let m = v["num_envs"].as_u64().unwrap() as usize;
                let n = v["n_robots"].as_u64().unwrap() as usize;
                for _ in 0..3 {
                    let body = codec::encode_step_request(Format::Safetensors, &vec![30.0; m * n * 2], m, n).unwrap();
                    let (s, a) = f.call("POST", &format!("/v1/sessions/{new_id}/step"), None, body);
                    check_answer(s, &a)?;
                    prop_assert_eq!(s, 200);
                }
                let (s, _) = f.call("DELETE", &format!("/v1/sessions/{new_id}"), None, vec![]);
                prop_assert_eq!(s, 204);
            }
            prop_assert_eq!(f.valid_step(), 200);
            Ok(())
        })?;
    }
}
