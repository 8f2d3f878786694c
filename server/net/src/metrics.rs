//! Prometheus text-format metrics: requests, errors, step latency, sessions.
//!
//! Hand-rolled (a few atomics and one small map) rather than a metrics crate:
//! four series do not justify a dependency tree.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// Upper bounds (seconds) of the step latency histogram buckets.
pub const STEP_BUCKETS: [f64; 14] = [
    50e-6, 100e-6, 250e-6, 500e-6, 1e-3, 2.5e-3, 5e-3, 10e-3, 25e-3, 50e-3, 100e-3, 250e-3, 1.0,
    5.0,
];

/// The counters of one server, over every transport.
#[derive(Default)]
pub struct Metrics {
    /// (route, method, status) -> count.
    requests: Mutex<BTreeMap<(String, String, u16), u64>>,
    /// error code -> count.
    errors: Mutex<BTreeMap<&'static str, u64>>,
    step_buckets: [AtomicU64; STEP_BUCKETS.len()],
    step_count: AtomicU64,
    step_sum_ns: AtomicU64,
}

impl Metrics {
    /// Counts one answered request.
    pub fn request(&self, route: &str, method: &str, status: u16) {
        let mut m = self.requests.lock().unwrap_or_else(|p| p.into_inner());
        *m.entry((route.to_string(), method.to_string(), status))
            .or_default() += 1;
    }

    /// Counts one error answer.
    pub fn error(&self, code: &'static str) {
        let mut m = self.errors.lock().unwrap_or_else(|p| p.into_inner());
        *m.entry(code).or_default() += 1;
    }

    /// Records the service time of one successful step.
    pub fn step_latency(&self, d: Duration) {
        let s = d.as_secs_f64();
        for (b, le) in self.step_buckets.iter().zip(STEP_BUCKETS) {
            if s <= le {
                b.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.step_count.fetch_add(1, Ordering::Relaxed);
        self.step_sum_ns
            .fetch_add(d.as_nanos() as u64, Ordering::Relaxed);
    }

    /// The Prometheus text exposition (version 0.0.4).
    pub fn render(&self, sessions: usize) -> String {
        let mut o = String::new();
        o.push_str("# HELP codimad_requests_total Requests answered (HTTP; zenoh queries as route zenoh:..., method QUERY).\n");
        o.push_str("# TYPE codimad_requests_total counter\n");
        for ((route, method, status), n) in self
            .requests
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
        {
            let _ = writeln!(
                o,
                "codimad_requests_total{{route=\"{route}\",method=\"{method}\",status=\"{status}\"}} {n}"
            );
        }
        o.push_str("# HELP codimad_errors_total Error answers by code.\n");
        o.push_str("# TYPE codimad_errors_total counter\n");
        for (code, n) in self.errors.lock().unwrap_or_else(|p| p.into_inner()).iter() {
            let _ = writeln!(o, "codimad_errors_total{{code=\"{code}\"}} {n}");
        }
        o.push_str("# HELP codimad_step_latency_seconds Server time of successful steps (decode, step, encode).\n");
        o.push_str("# TYPE codimad_step_latency_seconds histogram\n");
        for (b, le) in self.step_buckets.iter().zip(STEP_BUCKETS) {
            let _ = writeln!(
                o,
                "codimad_step_latency_seconds_bucket{{le=\"{le}\"}} {}",
                b.load(Ordering::Relaxed)
            );
        }
        let count = self.step_count.load(Ordering::Relaxed);
        let _ = writeln!(
            o,
            "codimad_step_latency_seconds_bucket{{le=\"+Inf\"}} {count}"
        );
        let _ = writeln!(
            o,
            "codimad_step_latency_seconds_sum {}",
            self.step_sum_ns.load(Ordering::Relaxed) as f64 * 1e-9
        );
        let _ = writeln!(o, "codimad_step_latency_seconds_count {count}");
        o.push_str("# HELP codimad_sessions Live sessions.\n");
        o.push_str("# TYPE codimad_sessions gauge\n");
        let _ = writeln!(o, "codimad_sessions {sessions}");
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_is_cumulative() {
        let m = Metrics::default();
        m.step_latency(Duration::from_micros(70));
        m.step_latency(Duration::from_millis(3));
        m.request("/v1/sessions/{id}/step", "POST", 200);
        m.error("shape_mismatch");
        let t = m.render(2);
        assert!(t.contains("codimad_step_latency_seconds_bucket{le=\"0.0001\"} 1\n"));
        assert!(t.contains("codimad_step_latency_seconds_bucket{le=\"0.005\"} 2\n"));
        assert!(t.contains("codimad_step_latency_seconds_count 2\n"));
        assert!(t.contains("codimad_errors_total{code=\"shape_mismatch\"} 1\n"));
        assert!(t.contains("codimad_sessions 2\n"));
    }
}
