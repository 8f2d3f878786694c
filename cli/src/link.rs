//! A shaped link on loopback: a TCP proxy on 127.0.0.1 that gives each
//! direction of every connection a rate and a one-way delay, as toxiproxy's
//! bandwidth and latency toxics do, for `codimad bench transport --link`.
//!
//! Model: bytes leave in the order they came, one chunk (at most 64 KiB, as
//! read) at a time, each taking `8 · len / rate` seconds on the wire after
//! the one before it (a token bucket one chunk deep), then arrive `delay`
//! later. The writer sleeps until just before a chunk's arrival time and
//! yields the core for the last 150 µs, so that the OS's late wake-ups do
//! not add to the link's delay. Nothing leaves loopback: the proxy listens
//! on 127.0.0.1 and connects to a 127.0.0.1 upstream.
//!
//! # Layout
//! - [`LinkSpec`]: `RATE[,DELAY]` as the option gives it (`1gbit,0.25ms`).
//! - [`ShapedLink`]: the proxy; [`ShapedLink::addr`] is where to connect.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::str::FromStr;
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

/// A link's rate and one-way delay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkSpec {
    /// Bits per second, each direction.
    pub rate_bps: f64,
    /// Added one-way delay.
    pub delay: Duration,
}

impl std::fmt::Display for LinkSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self.rate_bps;
        let rate = if r >= 1e9 {
            format!("{} Gbit/s", r / 1e9)
        } else {
            format!("{} Mbit/s", r / 1e6)
        };
        write!(f, "{rate}, {} ms one way", self.delay.as_secs_f64() * 1e3)
    }
}

/// `1gbit`, `100mbit`, `2.5gbit`, `500kbit` or plain bits per second.
fn parse_rate(s: &str) -> Result<f64> {
    let t = s.trim().to_ascii_lowercase();
    let t = t.strip_suffix("/s").unwrap_or(&t);
    let (num, mult) = [("gbit", 1e9), ("mbit", 1e6), ("kbit", 1e3), ("bit", 1.0)]
        .iter()
        .find_map(|(suf, m)| t.strip_suffix(suf).map(|n| (n, *m)))
        .unwrap_or((t, 1.0));
    let v: f64 = num
        .trim()
        .parse()
        .with_context(|| format!("link rate `{s}`: write e.g. 1gbit or 100mbit"))?;
    let bps = v * mult;
    if !(bps.is_finite() && (1e3..=1e12).contains(&bps)) {
        bail!("link rate `{s}` must be in [1 kbit/s, 1 Tbit/s]");
    }
    Ok(bps)
}

/// `0.25ms`, `1ms`, `250us`, `0` (no delay).
fn parse_delay(s: &str) -> Result<Duration> {
    let t = s.trim().to_ascii_lowercase();
    let (num, mult) = [("ms", 1e-3), ("us", 1e-6), ("s", 1.0)]
        .iter()
        .find_map(|(suf, m)| t.strip_suffix(suf).map(|n| (n, *m)))
        .unwrap_or((&t, 1e-3));
    let v: f64 = num
        .trim()
        .parse()
        .with_context(|| format!("link delay `{s}`: write e.g. 0.25ms or 1ms"))?;
    if !(v.is_finite() && (0.0..=10.0).contains(&(v * mult))) {
        bail!("link delay `{s}` must be in [0, 10 s]");
    }
    Ok(Duration::from_secs_f64(v * mult))
}

impl FromStr for LinkSpec {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        let (rate, delay) = match s.split_once(',') {
            Some((r, d)) => (r, Some(d)),
            None => (s, None),
        };
        Ok(Self {
            rate_bps: parse_rate(rate)?,
            delay: delay.map(parse_delay).transpose()?.unwrap_or_default(),
        })
    }
}

/// The proxy: accepts on 127.0.0.1 and forwards each connection to the
/// upstream through two shaped pipes. All the connections of one proxy
/// share its link: one wire each way, so K connections in flight together
/// (HTTP opens one per concurrent request) split the rate, as on a real
/// link. It runs until the process ends.
pub struct ShapedLink {
    addr: SocketAddr,
}

impl ShapedLink {
    /// Starts a proxy to `upstream` (a loopback address).
    pub fn start(upstream: SocketAddr, spec: LinkSpec) -> Result<Self> {
        if !upstream.ip().is_loopback() {
            bail!("the shaped link forwards to loopback only, not {upstream}");
        }
        let listener = TcpListener::bind("127.0.0.1:0").context("shaped link: bind")?;
        let addr = listener.local_addr()?;
        let wires = Wires {
            up: Arc::new(Mutex::new(Instant::now())),
            down: Arc::new(Mutex::new(Instant::now())),
        };
        std::thread::Builder::new()
            .name("link-accept".into())
            .spawn(move || {
                for client in listener.incoming().flatten() {
                    if let Err(e) = connect_pipes(client, upstream, spec, &wires) {
                        tracing::warn!("shaped link: {e:#}");
                    }
                }
            })?;
        Ok(Self { addr })
    }

    /// Where clients connect instead of the upstream.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

/// When each direction's wire is next free, shared by every connection of
/// a proxy.
#[derive(Clone)]
struct Wires {
    up: Arc<Mutex<Instant>>,
    down: Arc<Mutex<Instant>>,
}

fn connect_pipes(
    client: TcpStream,
    upstream: SocketAddr,
    spec: LinkSpec,
    wires: &Wires,
) -> Result<()> {
    let server = TcpStream::connect(upstream).context("connecting upstream")?;
    for s in [&client, &server] {
        s.set_nodelay(true)?;
    }
    let w = wires.clone();
    pipe(
        "link-up",
        client.try_clone()?,
        server.try_clone()?,
        spec,
        w.up,
    )?;
    pipe("link-down", server, client, spec, w.down)?;
    Ok(())
}

/// Puts `n` bytes read `now` on the shared `wire` and returns when they
/// arrive at the far end: after the bytes ahead of them have left, their
/// own time on the wire, and the delay.
fn arrival(wire: &Mutex<Instant>, now: Instant, n: usize, spec: LinkSpec) -> Instant {
    let on_wire = Duration::from_secs_f64(8.0 * n as f64 / spec.rate_bps);
    // A poisoned lock still holds a valid instant (a writer cannot leave it
    // half-written).
    let mut free = wire
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    *free = (*free).max(now) + on_wire;
    *free + spec.delay
}

/// One direction: a reader thread that stamps each chunk with its arrival
/// time at the far end, and a writer thread that delivers it then.
fn pipe(
    name: &str,
    mut from: TcpStream,
    mut to: TcpStream,
    spec: LinkSpec,
    wire: Arc<Mutex<Instant>>,
) -> Result<()> {
    let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
    std::thread::Builder::new()
        .name(format!("{name}-rx"))
        .spawn(move || {
            let mut buf = vec![0u8; 64 * 1024];
            while let Ok(n) = from.read(&mut buf) {
                if n == 0 {
                    break;
                }
                let at = arrival(&wire, Instant::now(), n, spec);
                if tx.send((at, buf[..n].to_vec())).is_err() {
                    break;
                }
            }
        })?;
    std::thread::Builder::new()
        .name(format!("{name}-tx"))
        .spawn(move || {
            for (at, chunk) in rx {
                wait_until(at);
                if to.write_all(&chunk).is_err() {
                    break;
                }
            }
            let _ = to.shutdown(Shutdown::Write);
        })?;
    Ok(())
}

/// How early a waiting writer stops sleeping and starts yielding: Linux
/// wakes a sleeping thread 50–100 µs after the time it asked for (the timer
/// slack and the scheduler), which at 1 Gbit/s is the time 6–12 KB take on
/// the wire.
const SPIN: Duration = Duration::from_micros(150);

/// Returns at `at` (or at once if it has passed): sleeps until [`SPIN`]
/// before it, then yields the core until it comes.
fn wait_until(at: Instant) {
    loop {
        let now = Instant::now();
        let Some(left) = at.checked_duration_since(now).filter(|d| !d.is_zero()) else {
            return;
        };
        match left.checked_sub(SPIN) {
            Some(sleep) if !sleep.is_zero() => std::thread::sleep(sleep),
            _ => std::thread::yield_now(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn link_specs_parse_and_refuse_nonsense() {
        let l: LinkSpec = "1gbit,0.25ms".parse().unwrap();
        assert_eq!(l.rate_bps, 1e9);
        assert_eq!(l.delay, Duration::from_micros(250));
        let l: LinkSpec = "100mbit,1ms".parse().unwrap();
        assert_eq!((l.rate_bps, l.delay), (1e8, Duration::from_millis(1)));
        assert_eq!("5e6".parse::<LinkSpec>().unwrap().delay, Duration::ZERO);
        assert_eq!("5e6".parse::<LinkSpec>().unwrap().rate_bps, 5e6);
        for bad in [
            "",
            "fast",
            "-1gbit",
            "1gbit,soon",
            "1gbit,-1ms",
            "0mbit",
            "1e-20bit",
            "9e99",
        ] {
            assert!(bad.parse::<LinkSpec>().is_err(), "{bad}");
        }
    }

    /// The writer's wait never ends before the chunk's time, whether that
    /// is past, inside the yielding window or beyond it.
    #[test]
    fn wait_until_never_returns_early() {
        for us in [0u64, 20, 140, 160, 400, 2_000] {
            let at = Instant::now() + Duration::from_micros(us);
            wait_until(at);
            assert!(Instant::now() >= at, "returned before +{us} us");
        }
    }

    /// Chunks put on one wire at the same moment leave one after another,
    /// whichever connection they come from: two 1 MB chunks at 80 Mbit/s
    /// arrive 0.1 s apart, each after the delay.
    #[test]
    fn connections_share_the_wire() {
        let spec: LinkSpec = "80mbit,1ms".parse().unwrap();
        let wire = Mutex::new(Instant::now());
        let now = Instant::now();
        let a = arrival(&wire, now, 1_000_000, spec);
        let b = arrival(&wire, now, 1_000_000, spec);
        let gap = b.duration_since(a).as_secs_f64();
        assert!((gap - 0.1).abs() < 1e-6, "gap {gap}");
        assert!(
            a >= now + Duration::from_millis(101),
            "the first waits its own time and the delay"
        );
    }

    /// The proxy delivers every byte, and a 1 MB answer at 80 Mbit/s takes
    /// at least its 0.1 s on the wire.
    #[test]
    fn the_proxy_forwards_at_its_rate() {
        let up = TcpListener::bind("127.0.0.1:0").unwrap();
        let up_addr = up.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            let (mut s, _) = up.accept().unwrap();
            let mut req = [0u8; 4];
            s.read_exact(&mut req).unwrap();
            s.write_all(&vec![req[0]; 1_000_000]).unwrap();
        });
        let link = ShapedLink::start(up_addr, "80mbit,1ms".parse().unwrap()).unwrap();
        let mut c = TcpStream::connect(link.addr()).unwrap();
        let t = Instant::now();
        c.write_all(&[9, 9, 9, 9]).unwrap();
        let mut got = vec![0u8; 1_000_000];
        c.read_exact(&mut got).unwrap();
        let secs = t.elapsed().as_secs_f64();
        assert!(got.iter().all(|&b| b == 9));
        assert!(secs >= 0.1, "1 MB at 80 Mbit/s took {secs} s");
        server.join().unwrap();
    }
}
