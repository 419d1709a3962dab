//! Zenoh-style endpoints (`tcp/HOST:PORT`, `udp/HOST:PORT`) and link specs
//! (`[NAME@]LISTEN=UPSTREAM`).

use std::fmt;
use std::net::{SocketAddr, ToSocketAddrs};

use serde::Serialize;

/// Transport of a link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Proto {
    Tcp,
    Udp,
}

impl fmt::Display for Proto {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Proto::Tcp => "tcp",
            Proto::Udp => "udp",
        })
    }
}

/// A resolved endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Endpoint {
    pub proto: Proto,
    pub addr: SocketAddr,
}

impl fmt::Display for Endpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.proto, self.addr)
    }
}

impl Serialize for Endpoint {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// Endpoint or link-spec parse error (message is user-facing).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ParseError(pub String);

impl std::str::FromStr for Endpoint {
    type Err = ParseError;

    /// Parses `tcp/HOST:PORT` or `udp/HOST:PORT` (IPv6 as `[::1]:PORT`);
    /// host names are resolved once, now.
    fn from_str(s: &str) -> Result<Self, ParseError> {
        let err = |why: &str| {
            ParseError(format!(
                "malformed endpoint {s:?}: {why} (expected tcp/HOST:PORT or udp/HOST:PORT)"
            ))
        };
        let (proto, rest) = s.split_once('/').ok_or_else(|| err("missing protocol"))?;
        let proto = match proto {
            "tcp" => Proto::Tcp,
            "udp" => Proto::Udp,
            _ => return Err(err("protocol must be tcp or udp")),
        };
        if rest.contains(['?', '#', '/']) {
            return Err(err("zenoh metadata/config suffixes are not supported"));
        }
        let addr = rest
            .to_socket_addrs()
            .map_err(|e| err(&e.to_string()))?
            .next()
            .ok_or_else(|| err("host did not resolve"))?;
        Ok(Endpoint { proto, addr })
    }
}

/// One proxied link: listen here, forward to `upstream`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct LinkSpec {
    pub name: String,
    pub listen: Endpoint,
    pub upstream: Endpoint,
}

impl LinkSpec {
    /// Parses `[NAME@]LISTEN=UPSTREAM`, e.g. `t1@tcp/127.0.0.1:7000=tcp/127.0.0.1:7447`.
    /// Without a name, `default_name` is used.
    pub fn parse(s: &str, default_name: &str) -> Result<Self, ParseError> {
        let (name, rest) = match s.split_once('@') {
            Some((n, r)) if !n.is_empty() && !n.contains(['/', '=']) => (n.to_string(), r),
            Some(_) => return Err(ParseError(format!("malformed link {s:?}: bad NAME@"))),
            None => (default_name.to_string(), s),
        };
        let (l, u) = rest.split_once('=').ok_or_else(|| {
            ParseError(format!(
                "malformed link {s:?}: expected [NAME@]LISTEN=UPSTREAM, \
                 e.g. tcp/127.0.0.1:7000=tcp/127.0.0.1:7447"
            ))
        })?;
        let listen: Endpoint = l.parse()?;
        let upstream: Endpoint = u.parse()?;
        if listen.proto != upstream.proto {
            return Err(ParseError(format!(
                "malformed link {s:?}: listen is {} but upstream is {}",
                listen.proto, upstream.proto
            )));
        }
        if upstream.addr.port() == 0 || upstream.addr.ip().is_unspecified() {
            return Err(ParseError(format!(
                "link {s:?}: the upstream {upstream} is no address to forward to (port 0 or an unspecified IP)"
            )));
        }
        // Listening on the address it forwards to, each packet or connection would come back
        // to netem itself (it fanned out to 64 self-connections).
        let same_host = listen.addr.ip() == upstream.addr.ip()
            || (listen.addr.ip().is_unspecified() && upstream.addr.ip().is_loopback());
        if same_host && listen.addr.port() == upstream.addr.port() {
            return Err(ParseError(format!(
                "link {s:?}: listens on the address it forwards to, so it would relay to itself"
            )));
        }
        Ok(LinkSpec {
            name,
            listen,
            upstream,
        })
    }

    pub fn proto(&self) -> Proto {
        self.listen.proto
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_endpoints() {
        let e: Endpoint = "tcp/127.0.0.1:7447".parse().unwrap();
        assert_eq!(e.proto, Proto::Tcp);
        assert_eq!(e.addr.port(), 7447);
        assert_eq!(e.to_string(), "tcp/127.0.0.1:7447");
        let e: Endpoint = "udp/[::1]:9".parse().unwrap();
        assert_eq!(e.proto, Proto::Udp);
        assert!(e.addr.is_ipv6());
        let e: Endpoint = "tcp/localhost:0".parse().unwrap();
        assert!(e.addr.ip().is_loopback());
    }

    #[test]
    fn rejects_bad_endpoints() {
        for s in [
            "127.0.0.1:7447",
            "quic/127.0.0.1:1",
            "tcp/127.0.0.1",
            "tcp/127.0.0.1:99999",
            "tcp/127.0.0.1:7447?x=1",
            "tcp/",
        ] {
            let e = s.parse::<Endpoint>().unwrap_err();
            assert!(e.0.contains(s), "{e}");
        }
    }

    #[test]
    fn refuses_a_link_to_itself_or_to_no_address() {
        for s in [
            "udp/127.0.0.1:47060=udp/127.0.0.1:47060",
            "tcp/0.0.0.0:7000=tcp/127.0.0.1:7000",
            "tcp/127.0.0.1:0=tcp/127.0.0.1:0",
            "tcp/127.0.0.1:0=tcp/0.0.0.0:7447",
        ] {
            let e = LinkSpec::parse(s, "x").unwrap_err();
            assert!(e.0.contains(s), "{e}");
        }
        // Another port of the same host is a link (the demo's).
        assert!(LinkSpec::parse("tcp/127.0.0.1:7000=tcp/127.0.0.1:7447", "x").is_ok());
    }

    #[test]
    fn parses_links() {
        let l = LinkSpec::parse("tcp/127.0.0.1:0=tcp/127.0.0.1:7447", "link0").unwrap();
        assert_eq!(l.name, "link0");
        assert_eq!(l.proto(), Proto::Tcp);
        let l = LinkSpec::parse("t2@udp/127.0.0.1:0=udp/127.0.0.1:9", "x").unwrap();
        assert_eq!(l.name, "t2");
        assert!(LinkSpec::parse("tcp/127.0.0.1:0=udp/127.0.0.1:9", "x").is_err());
        assert!(LinkSpec::parse("tcp/127.0.0.1:0", "x").is_err());
        assert!(LinkSpec::parse("@tcp/127.0.0.1:0=tcp/127.0.0.1:1", "x").is_err());
    }
}
