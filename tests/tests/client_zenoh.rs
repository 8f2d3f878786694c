//! zenoh-only behaviour of the client: discovery of the servers of a
//! network, and a query slower than the request timeout. (Bad queries and
//! their error codes are in the table of `client_errors.rs`, which runs over
//! HTTP and zenoh.)

mod util;

use std::time::Duration;

use codimad_server::Limits;
use util::{start_dual_server_with, zenoh_session};
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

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
