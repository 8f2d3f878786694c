//! How a zenoh session joins the network (feature `zenoh`): the
//! loopback-safe config both the server and the client open, and the zenoh
//! encodings of the body formats.
//!
//! # Layout
//! - [`NetConfig`] and [`ZenohMode`]: endpoints, mode, scouting; checked by
//!   [`NetConfig::to_zenoh`] (TCP only, loopback unless allowed).
//! - [`open`]: a session, falling back to no shared memory where zenoh
//!   cannot lock it.
//! - [`format_of`] / [`encoding_of`]: body formats as zenoh encodings.

use std::net::IpAddr;

use ::zenoh::bytes::Encoding;
use ::zenoh::Session;

use crate::codec::Format;
use crate::error::ApiResult;

/// A zenoh config that cannot be used, or a session that did not open.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct NetError(pub String);

/// The role of a zenoh session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Talks to other peers directly (the default).
    #[default]
    Peer,
    /// Routes for clients and peers.
    Router,
    /// Connects to one router or peer; never listens.
    Client,
}

impl ZenohMode {
    /// zenoh's name of the mode.
    pub fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Router => "router",
            ZenohMode::Client => "client",
        }
    }
}

impl std::str::FromStr for ZenohMode {
    type Err = NetError;

    fn from_str(s: &str) -> Result<Self, NetError> {
        [ZenohMode::Peer, ZenohMode::Router, ZenohMode::Client]
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| {
                NetError(format!(
                    "zenoh mode `{s}` is not one of peer, router, client"
                ))
            })
    }
}

/// How a zenoh session joins the network.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NetConfig {
    /// Peer (default), router or client.
    pub mode: ZenohMode,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Multicast scouting. Off unless asked: it sends UDP datagrams to
    /// 224.0.0.224, off the loopback interface.
    pub multicast_scouting: bool,
    /// Accept endpoints that are not loopback addresses.
    pub allow_remote: bool,
    /// zenoh's shared memory for large payloads between processes of one
    /// host (on by default; off, every byte crosses the socket, as between
    /// hosts).
    pub shared_memory: bool,
    /// zenoh's access control, the `access_control` section of its config
    /// (for robot-I/O deployments: [`crate::robot_io::access_control`]).
    /// It tells sessions apart by the user name they authenticated with.
    pub access_control: Option<serde_json::Value>,
    /// A `user:password` file (one per line): sessions connecting to this
    /// one must authenticate as one of them.
    pub users_file: Option<std::path::PathBuf>,
    /// The user name and password this session authenticates with.
    pub credentials: Option<Credentials>,
}

/// A zenoh user name and password (user-password authentication).
#[derive(Clone, PartialEq, Eq)]
pub struct Credentials {
    /// The user name (access control's subjects match it).
    pub user: String,
    /// The password.
    pub password: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials")
            .field("user", &self.user)
            .field("password", &"<hidden>")
            .finish()
    }
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            allow_remote: false,
            shared_memory: true,
            access_control: None,
            users_file: None,
            credentials: None,
        }
    }
}

/// Whether `endpoint` (`tcp/HOST:PORT`, maybe with `#...` options) names a
/// loopback address. Host names other than `localhost` are not loopback.
pub fn is_loopback_endpoint(endpoint: &str) -> bool {
    let Some(addr) = endpoint
        .split(['#', '?'])
        .next()
        .and_then(|e| e.split_once('/'))
        .map(|(_, a)| a)
    else {
        return false;
    };
    let Some((host, _port)) = addr.rsplit_once(':') else {
        return false;
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

impl NetConfig {
    /// A peer listening on `listen` and connecting to `connect`.
    pub fn peer(listen: &[&str], connect: &[&str]) -> Self {
        Self {
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            ..Self::default()
        }
    }

    /// A client (no listener) connecting to `connect`.
    pub fn client(connect: &[&str]) -> Self {
        Self {
            mode: ZenohMode::Client,
            connect: connect.iter().map(|s| s.to_string()).collect(),
            ..Self::default()
        }
    }

    /// The zenoh config: only the endpoints given, multicast scouting as set.
    ///
    /// Refuses endpoints that are not `tcp/...`, and non-loopback endpoints
    /// unless [`NetConfig::allow_remote`] is set.
    pub fn to_zenoh(&self) -> Result<::zenoh::Config, NetError> {
        if self.mode == ZenohMode::Client && self.connect.is_empty() {
            return Err(NetError(
                "a zenoh client needs at least one endpoint to connect to".into(),
            ));
        }
        for e in self.listen.iter().chain(&self.connect) {
            if !e.starts_with("tcp/") {
                return Err(NetError(format!(
                    "zenoh endpoint `{e}` is not supported: use tcp/HOST:PORT (only TCP is built in)"
                )));
            }
            if !self.allow_remote && !is_loopback_endpoint(e) {
                return Err(NetError(format!(
                    "zenoh endpoint `{e}` is not a loopback address; pass the allow-remote option to use it"
                )));
            }
        }
        let mut c = ::zenoh::Config::default();
        let json = |v: &Vec<String>| serde_json::to_string(v).expect("strings serialize");
        let set = |c: &mut ::zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v)
                .map_err(|e| NetError(format!("zenoh config `{k}` = {v}: {e}")))
        };
        set(&mut c, "mode", format!("\"{}\"", self.mode.as_str()))?;
        set(&mut c, "listen/endpoints", json(&self.listen))?;
        set(&mut c, "connect/endpoints", json(&self.connect))?;
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
        )?;
        // Keep retrying a connect endpoint that is not up yet (a server
        // started just before or after its peer).
        set(&mut c, "connect/timeout_ms", "-1".into())?;
        set(&mut c, "connect/exit_on_failure", "false".into())?;
        // No administration space to answer for; no timestamps needed.
        set(&mut c, "adminspace/enabled", "false".into())?;
        if !self.shared_memory {
            set(&mut c, "transport/shared_memory/enabled", "false".into())?;
        }
        self.set_auth(&mut c)?;
        // Expert tuning: `CODIMAD_ZENOH_CONFIG="key=json5;key=json5"` sets
        // any other zenoh config key (docs/protocol.md). Endpoints and
        // scouting stay as checked above.
        if let Ok(extra) = std::env::var("CODIMAD_ZENOH_CONFIG") {
            for kv in extra.split(';').filter(|kv| !kv.trim().is_empty()) {
                let (k, v) = kv.split_once('=').ok_or_else(|| {
                    NetError(format!("CODIMAD_ZENOH_CONFIG: `{kv}` is not key=value"))
                })?;
                let k = k.trim();
                if k.starts_with("listen") || k.starts_with("connect") || k.starts_with("scouting")
                {
                    return Err(NetError(format!(
                        "CODIMAD_ZENOH_CONFIG may not set `{k}` (endpoints and scouting have their own options)"
                    )));
                }
                set(&mut c, k, v.trim().to_string())?;
            }
        }
        Ok(c)
    }
}

impl NetConfig {
    /// Access control and user-password authentication, where set.
    fn set_auth(&self, c: &mut ::zenoh::Config) -> Result<(), NetError> {
        let set = |c: &mut ::zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v)
                .map_err(|e| NetError(format!("zenoh config `{k}`: {e}")))
        };
        if let Some(cr) = &self.credentials {
            let v = serde_json::json!({"user": cr.user, "password": cr.password});
            set(c, "transport/auth/usrpwd", v.to_string())?;
        }
        if let Some(f) = &self.users_file {
            if !f.is_file() {
                return Err(NetError(format!(
                    "the zenoh users file {} does not exist",
                    f.display()
                )));
            }
            let v = serde_json::Value::String(f.display().to_string());
            set(c, "transport/auth/usrpwd/dictionary_file", v.to_string())?;
        }
        if let Some(acl) = &self.access_control {
            set(c, "access_control", acl.to_string())?;
        }
        Ok(())
    }
}

/// Replaces a port 0 in a `tcp/127.0.0.1:0` endpoint by a free port (zenoh
/// does not tell loopback locators back), so the caller knows the address.
fn pick_port(endpoint: &str) -> Result<String, NetError> {
    let Some(addr) = endpoint.strip_prefix("tcp/") else {
        return Ok(endpoint.to_string());
    };
    let (addr, opts) = match addr.split_once('#') {
        Some((a, o)) => (a, format!("#{o}")),
        None => (addr, String::new()),
    };
    match addr.parse::<std::net::SocketAddr>() {
        Ok(sa) if sa.port() == 0 => {
            let l = std::net::TcpListener::bind(sa)
                .map_err(|e| NetError(format!("no free port on {}: {e}", sa.ip())))?;
            let port = l.local_addr().map_err(|e| NetError(e.to_string()))?.port();
            Ok(format!(
                "tcp/{}{opts}",
                std::net::SocketAddr::new(sa.ip(), port)
            ))
        }
        _ => Ok(endpoint.to_string()),
    }
}

/// Opens a zenoh session with `net`; also returns its first listening
/// endpoint, with the real port where `net` asked for port 0.
pub async fn open(net: &NetConfig) -> Result<(Session, Option<String>), NetError> {
    let mut net = net.clone();
    net.listen = net
        .listen
        .iter()
        .map(|e| pick_port(e))
        .collect::<Result<_, _>>()?;
    let config = net.to_zenoh()?;
    let session = match ::zenoh::open(config.clone()).await {
        Err(e) if is_shared_memory_error(&e.to_string()) => {
            shared_memory_off_warning(&e.to_string());
            ::zenoh::open(without_shared_memory(config)?).await
        }
        r => r,
    }
    .map_err(|e| NetError(format!("cannot open the zenoh session: {e}")))?;
    Ok((session, net.listen.first().cloned()))
}

/// Whether opening a session failed in zenoh's shared memory: it locks its
/// segments in memory (`mlock`), which a small locked-memory limit (`ulimit
/// -l`, 64 KiB in some containers) or a full `/dev/shm` refuses.
pub fn is_shared_memory_error(message: &str) -> bool {
    message.to_ascii_lowercase().contains("shm")
}

/// `config` with zenoh's shared memory off: bodies then cross the socket
/// on one host too (correct, slower at large M).
pub fn without_shared_memory(mut config: ::zenoh::Config) -> Result<::zenoh::Config, NetError> {
    config
        .insert_json5("transport/shared_memory/enabled", "false")
        .map_err(|e| NetError(format!("cannot turn zenoh's shared memory off: {e}")))?;
    Ok(config)
}

/// Says, once per session, that shared memory was turned off and why.
pub fn shared_memory_off_warning(error: &str) {
    tracing::warn!(
        "zenoh shared memory is unavailable here ({error}); opening the session without it \
         (raise `ulimit -l` or free /dev/shm to get it back, see docs/protocol.md)"
    );
}

/// The body format named by a zenoh encoding; no encoding, or zenoh's
/// default `zenoh/bytes`, means safetensors, as a missing `Content-Type`.
pub fn format_of(encoding: Option<&Encoding>) -> ApiResult<Format> {
    match encoding {
        None => Ok(Format::Safetensors),
        Some(e) if *e == Encoding::ZENOH_BYTES || *e == Encoding::default() => {
            Ok(Format::Safetensors)
        }
        Some(e) => Format::from_content_type(Some(&e.to_string())),
    }
}

/// The zenoh encoding of a body format.
pub fn encoding_of(fmt: Format) -> Encoding {
    match fmt {
        Format::Json => Encoding::APPLICATION_JSON,
        Format::Safetensors => Encoding::APPLICATION_OCTET_STREAM,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_endpoints() {
        assert!(is_loopback_endpoint("tcp/127.0.0.1:7447"));
        assert!(is_loopback_endpoint("tcp/127.5.0.1:1"));
        assert!(is_loopback_endpoint("tcp/[::1]:7447"));
        assert!(is_loopback_endpoint("tcp/localhost:7447"));
        assert!(is_loopback_endpoint("tcp/127.0.0.1:7447#iface=lo"));
        assert!(!is_loopback_endpoint("tcp/0.0.0.0:7447"));
        assert!(!is_loopback_endpoint("tcp/[::]:7447"));
        assert!(!is_loopback_endpoint("tcp/192.168.1.2:7447"));
        assert!(!is_loopback_endpoint("tcp/example.org:7447"));
        assert!(!is_loopback_endpoint("nonsense"));
    }

    #[test]
    fn configs_refuse_what_leaves_loopback() {
        let ok = NetConfig::peer(&["tcp/127.0.0.1:0"], &[]);
        let c = ok.to_zenoh().unwrap();
        let text = format!("{c}");
        assert!(text.contains("127.0.0.1"), "{text}");
        assert!(NetConfig::peer(&["tcp/0.0.0.0:7447"], &[])
            .to_zenoh()
            .is_err());
        assert!(NetConfig::peer(&["udp/127.0.0.1:7447"], &[])
            .to_zenoh()
            .is_err());
        assert!(NetConfig::client(&[]).to_zenoh().is_err());
        // The opt-in does not lift the transport rule (TCP only).
        let opted_in = NetConfig {
            allow_remote: true,
            ..NetConfig::peer(&["udp/127.0.0.1:7447"], &[])
        };
        assert!(opted_in.to_zenoh().is_err());
        assert!("hub".parse::<ZenohMode>().is_err());
        assert_eq!("router".parse::<ZenohMode>().unwrap(), ZenohMode::Router);
    }

    #[test]
    fn encodings_name_formats() {
        assert_eq!(format_of(None).unwrap(), Format::Safetensors);
        assert_eq!(
            format_of(Some(&Encoding::ZENOH_BYTES)).unwrap(),
            Format::Safetensors
        );
        for f in [Format::Json, Format::Safetensors] {
            assert_eq!(format_of(Some(&encoding_of(f))).unwrap(), f);
        }
        let e = format_of(Some(&Encoding::TEXT_PLAIN)).unwrap_err();
        assert_eq!(e.code, crate::ErrorCode::UnsupportedMediaType);
    }
}
