//! Scale-out over zenoh: two `codimad serve` processes joined into one zenoh
//! network (the second connects to the first), one client that reaches both
//! through a single connection, distinct sessions on each, every trajectory
//! bitwise that of an in-process twin; then SIGTERM stops both cleanly. On
//! Linux it also checks from /proc that the servers hold no UDP socket and no
//! TCP socket off loopback (multicast scouting is off).

mod common;

use std::time::Duration;

use common::{free_port, Server};

use codimad_client::{EnvBatch, Format, LocalBatch, ZenohClient};
use codimad_server::zenoh::NetConfig;
use codimad_server::CreateBatch;
use codimad_sim::TaskKind;

/// (proto, local, remote) of every inet socket `pid` holds, addresses as
/// in /proc/net (hex).
#[cfg(target_os = "linux")]
fn sockets(pid: u32) -> Vec<(String, String, String)> {
    let inodes: std::collections::HashSet<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
        .filter_map(|l| {
            let s = l.to_string_lossy().into_owned();
            s.strip_prefix("socket:[")?
                .strip_suffix(']')
                .map(str::to_string)
        })
        .collect();
    let mut out = Vec::new();
    for proto in ["tcp", "tcp6", "udp", "udp6"] {
        let table = std::fs::read_to_string(format!("/proc/{pid}/net/{proto}")).unwrap();
        for row in table.lines().skip(1) {
            let f: Vec<&str> = row.split_whitespace().collect();
            if f.len() > 9 && inodes.contains(f[9]) {
                out.push((proto.to_string(), f[1].to_string(), f[2].to_string()));
            }
        }
    }
    out
}

#[cfg(target_os = "linux")]
fn is_loopback_hex(addr: &str) -> bool {
    let ip = addr.split(':').next().unwrap();
    match ip.len() {
        // 127.x.y.z, little-endian: the last byte is 7F.
        8 => ip.ends_with("7F"),
        // ::1, or ::ffff:127.x.y.z.
        32 => {
            ip == "00000000000000000000000001000000"
                || (ip.starts_with("0000000000000000FFFF0000") && ip.ends_with("7F"))
        }
        _ => false,
    }
}

#[test]
fn two_servers_one_zenoh_network_one_client() {
    let (pa, pb) = (free_port(), free_port());
    let ea = format!("tcp/127.0.0.1:{pa}");
    let eb = format!("tcp/127.0.0.1:{pb}");
    let a = Server::start(&[
        "--http",
        "127.0.0.1:0",
        "--zenoh",
        &ea,
        "--server-id",
        "alpha",
    ]);
    let b = Server::start(&[
        "--http",
        "127.0.0.1:0",
        "--zenoh",
        &eb,
        "--zenoh-connect",
        &ea,
        "--server-id",
        "beta",
    ]);
    // The client knows only the first server's endpoint.
    let session = codimad_client::open_session(&NetConfig::client(&[&ea])).unwrap();
    let mut found = Vec::new();
    for _ in 0..100 {
        found = codimad_client::discover(&session, None, Duration::from_millis(500)).unwrap();
        if found.len() == 2 {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let ids: Vec<&str> = found.iter().map(|s| s.server_id.as_str()).collect();
    assert_eq!(ids, ["alpha", "beta"], "discovery through one endpoint");

    let wait = Duration::from_secs(10);
    let mut pairs = Vec::new();
    for (k, id) in ["alpha", "beta", "alpha", "beta"].iter().enumerate() {
        let client = ZenohClient::connect(session.clone(), id, None, wait).unwrap();
        let mut req = CreateBatch::new(TaskKind::ALL[k % 3], 4);
        req.seed = 500 + k as u64;
        let remote = client.create(&req, Format::Safetensors).unwrap();
        assert_eq!(remote.server_id(), *id);
        pairs.push((remote, LocalBatch::new(req).unwrap()));
    }
    for t in 0..120 {
        for (k, (remote, local)) in pairs.iter_mut().enumerate() {
            let len = remote.num_envs() * remote.n_robots() * 2;
            let a: Vec<f32> = (0..len)
                .map(|i| (((i * 31 + t * 7 + k) % 13) as f32 - 6.0) * 8.0)
                .collect();
            assert_eq!(
                remote.step(&a).unwrap(),
                local.step(&a).unwrap(),
                "batch {k} step {t}"
            );
        }
    }
    // Each server holds only its own sessions.
    let info = |id: &str| {
        ZenohClient::connect(session.clone(), id, None, wait)
            .unwrap()
            .info()
            .unwrap()
    };
    assert_eq!(info("alpha").sessions, 2);
    assert_eq!(info("beta").sessions, 2);

    #[cfg(target_os = "linux")]
    for pid in [a.pid(), b.pid()] {
        let socks = sockets(pid);
        assert!(!socks.is_empty(), "no sockets found for {pid}");
        for (proto, local, remote) in socks {
            assert!(
                proto.starts_with("tcp"),
                "{pid} holds a {proto} socket {local}"
            );
            assert!(
                is_loopback_hex(&local),
                "{pid}: {proto} {local} off loopback"
            );
            let unconnected = remote.trim_start_matches(['0', ':']).is_empty();
            assert!(
                unconnected || is_loopback_hex(&remote),
                "{pid}: {proto} to {remote} off loopback"
            );
        }
    }

    drop(pairs);
    assert_eq!(info("alpha").sessions, 0, "closed on drop");
    drop(session);
    assert!(a.stop().success(), "alpha exits cleanly on SIGTERM");
    assert!(b.stop().success(), "beta exits cleanly on SIGTERM");
}
