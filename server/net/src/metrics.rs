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

/// A latency histogram over [`STEP_BUCKETS`].
#[derive(Default)]
struct Histogram {
    buckets: [AtomicU64; STEP_BUCKETS.len()],
    count: AtomicU64,
    sum_ns: AtomicU64,
}

impl Histogram {
    fn record(&self, d: Duration) {
        let s = d.as_secs_f64();
        for (b, le) in self.buckets.iter().zip(STEP_BUCKETS) {
            if s <= le {
                b.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(
            u64::try_from(d.as_nanos()).unwrap_or(u64::MAX),
            Ordering::Relaxed,
        );
    }

    /// The series of `name` (its HELP line says `help`).
    fn render(&self, o: &mut String, name: &str, help: &str) {
        let _ = writeln!(o, "# HELP {name} {help}");
        let _ = writeln!(o, "# TYPE {name} histogram");
        for (b, le) in self.buckets.iter().zip(STEP_BUCKETS) {
            let _ = writeln!(
                o,
                "{name}_bucket{{le=\"{le}\"}} {}",
                b.load(Ordering::Relaxed)
            );
        }
        let count = self.count.load(Ordering::Relaxed);
        let _ = writeln!(o, "{name}_bucket{{le=\"+Inf\"}} {count}");
        let sum = self.sum_ns.load(Ordering::Relaxed) as f64 * 1e-9;
        let _ = writeln!(o, "{name}_sum {sum}");
        let _ = writeln!(o, "{name}_count {count}");
    }
}

/// The counters of one server, over every transport.
#[derive(Default)]
pub struct Metrics {
    /// (route, method, status) -> count.
    requests: Mutex<BTreeMap<(String, String, u16), u64>>,
    /// error code -> count.
    errors: Mutex<BTreeMap<&'static str, u64>>,
    steps: Histogram,
    /// Robot-I/O: observation publish to command receipt.
    robot_latency: Histogram,
    robot_missed: AtomicU64,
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
        self.steps.record(d);
    }

    /// Records a robot-I/O command that arrived for its step, `d` after its
    /// observation was published.
    pub fn robot_command(&self, d: Duration) {
        self.robot_latency.record(d);
    }

    /// Counts a robot-I/O step at which a robot's command was missing.
    pub fn robot_miss(&self) {
        self.robot_missed.fetch_add(1, Ordering::Relaxed);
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
        self.steps.render(
            &mut o,
            "codimad_step_latency_seconds",
            "Server time of successful steps (decode, step, encode).",
        );
        self.robot_latency.render(
            &mut o,
            "codimad_robot_io_latency_seconds",
            "Robot-I/O sessions: observation published to command received, per command on time.",
        );
        o.push_str("# HELP codimad_robot_io_missed_commands_total Robot-I/O steps at which a robot's command was missing (it kept its previous one).\n");
        o.push_str("# TYPE codimad_robot_io_missed_commands_total counter\n");
        let _ = writeln!(
            o,
            "codimad_robot_io_missed_commands_total {}",
            self.robot_missed.load(Ordering::Relaxed)
        );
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
        assert!(t.contains("codimad_robot_io_latency_seconds_count 0\n"));
        m.robot_command(Duration::from_micros(800));
        m.robot_miss();
        let t = m.render(0);
        assert!(t.contains("codimad_robot_io_latency_seconds_bucket{le=\"0.001\"} 1\n"));
        assert!(t.contains("codimad_robot_io_missed_commands_total 1\n"));
        assert!(t.contains("codimad_step_latency_seconds_count 2\n"));
    }
}
