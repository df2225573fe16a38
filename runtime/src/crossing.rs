//! Edges that cross hosts: which streams a host's bridge sends and receives, with what quality of
//! service, and the bridge's launch config. The bridge process itself (Zenoh) is the
//! `dexflow-bridge` crate; the runtime only plans it, so that nothing else links Zenoh.
//!
//! A graph whose nodes sit on several hosts runs as one `dexflow run GRAPH --host H` per machine.
//! Each starts H's nodes, H's recorder and, when an edge crosses H's boundary, H's bridge: it
//! subscribes to every stream produced on H that a node of another host reads, and publishes on H
//! every stream produced elsewhere that a node of H reads, under the stream's own service name, so
//! operators neither know nor care that an input comes from another machine. `dexflow run GRAPH`
//! without `--host` runs every node on this machine and starts no bridge.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::graph::{BridgeSpec, CheckedGraph};
use crate::record::codec::Kind;

/// The operator kind of the bridge process (`dexflow node` runs it).
pub const BRIDGE_KIND: &str = "bridge.zenoh";
/// The bridge's node id on each host (graph node ids cannot start with `_`).
pub const BRIDGE_NODE: &str = "_bridge";

/// How a crossing edge is carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Qos {
    /// Every sample, in order: the sender blocks (briefly) rather than drop, the receiver queues.
    /// Poses, hand joints, robot states and commands, action chunks, events.
    Reliable,
    /// The newest sample: under congestion the sender drops, and the receiver keeps only the
    /// latest. RGB-D frames and point clouds, where a late frame is worth less than the next.
    Latest,
}

impl Qos {
    /// The quality of service of a stream of `kind`.
    pub fn of(kind: Kind) -> Qos {
        match kind {
            Kind::Rgbd | Kind::PointCloud => Qos::Latest,
            _ => Qos::Reliable,
        }
    }

    /// `reliable` / `latest-only`.
    pub fn label(self) -> &'static str {
        match self {
            Qos::Reliable => "reliable",
            Qos::Latest => "latest-only",
        }
    }
}

/// One stream read on another host than the one producing it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Crossing {
    /// `node/output`.
    pub stream: String,
    /// The runtime type name.
    pub type_name: String,
    /// Its kind (every crossing stream has one: the checker refuses others).
    pub kind: Kind,
    /// The producer's host.
    pub from: String,
    /// The hosts of its readers, other than `from`.
    pub to: BTreeSet<String>,
    /// How it is carried.
    pub qos: Qos,
}

/// Every crossing stream of a checked graph, sorted by stream.
pub fn crossings(g: &CheckedGraph) -> Vec<Crossing> {
    let mut out: BTreeMap<String, Crossing> = BTreeMap::new();
    for (id, spec) in &g.spec.nodes {
        let Some(reader) = g.nodes.get(id) else {
            continue;
        };
        for input in spec.inputs.values() {
            let Some((src, port)) = input.source() else {
                continue;
            };
            let Some(producer) = g.nodes.get(src) else {
                continue;
            };
            if producer.host == reader.host {
                continue;
            }
            let Some(o) = producer.description.output(port) else {
                continue;
            };
            let Some(kind) = Kind::of_type_name(&o.type_name) else {
                continue;
            };
            let stream = format!("{src}/{port}");
            out.entry(stream.clone())
                .or_insert_with(|| Crossing {
                    stream,
                    type_name: o.type_name.clone(),
                    kind,
                    from: producer.host.clone(),
                    to: BTreeSet::new(),
                    qos: Qos::of(kind),
                })
                .to
                .insert(reader.host.clone());
        }
    }
    out.into_values().collect()
}

/// One stream a bridge carries.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BridgedStream {
    /// The runtime type name (checked against the peer's).
    pub type_name: String,
    /// How it is carried.
    pub qos: Qos,
    /// The other end: the producer's host for a received stream, the readers' hosts for a sent one.
    pub peers: BTreeSet<String>,
}

/// The bridge's launch config (`NodeLaunch::config` of the [`BRIDGE_KIND`] node). The streams it
/// sends are the launch's inputs and those it receives its outputs, keyed by `node/output`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BridgeConfig {
    /// This host.
    pub host: String,
    /// Every host this one shares an edge with.
    pub peers: BTreeSet<String>,
    /// Where this host's bridge listens and connects (empty: LAN discovery).
    pub endpoints: BridgeSpec,
    /// Streams sent to other hosts.
    pub send: BTreeMap<String, BridgedStream>,
    /// Streams received from other hosts.
    pub receive: BTreeMap<String, BridgedStream>,
    /// A peer silent for this long counts as gone (the Zenoh session lease), ms.
    pub lease_ms: u64,
}

/// Default Zenoh session lease of a bridge: a cut link is noticed within this time (Zenoh's own
/// default, 10 s, is far longer than any robot-side deadline).
pub const BRIDGE_LEASE_MS: u64 = 2000;

/// The Zenoh key expression a stream travels on.
pub fn stream_key(graph: &str, stream: &str) -> String {
    format!("dexflow/{graph}/{stream}")
}

/// The liveliness token of a host's bridge.
pub fn bridge_token(graph: &str, host: &str) -> String {
    format!("dexflow/{graph}/_bridge/{host}")
}

/// The queryable that answers a host's clock (the offset estimate's pings).
pub fn clock_key(graph: &str, host: &str) -> String {
    format!("dexflow/{graph}/_bridge/{host}/clock")
}

/// Checks one endpoint of a `bridge:` section: `tcp/<address>:<port>` (the only transport this
/// build of Zenoh has). The error says what is wrong.
pub fn check_endpoint(e: &str) -> Result<(), String> {
    let Some((proto, rest)) = e.split_once('/') else {
        return Err(format!(
            "endpoint `{e}` has no protocol (expected `tcp/<address>:<port>`)"
        ));
    };
    if proto != "tcp" {
        return Err(format!(
            "endpoint `{e}`: protocol `{proto}` is not available (this build's Zenoh has TCP only: `tcp/<address>:<port>`)"
        ));
    }
    let Some((addr, port)) = rest.rsplit_once(':') else {
        return Err(format!(
            "endpoint `{e}` has no port (`tcp/<address>:<port>`)"
        ));
    };
    if addr.is_empty() || addr == "[]" {
        return Err(format!("endpoint `{e}` has no address"));
    }
    if port.parse::<u16>().is_err() {
        return Err(format!("endpoint `{e}`: `{port}` is not a port (0-65535)"));
    }
    Ok(())
}

/// Whether two hosts' bridges find each other: both discover on the LAN, or one listens and the
/// other connects.
pub fn hosts_meet(a: &BridgeSpec, b: &BridgeSpec) -> bool {
    (a.is_discovery() && b.is_discovery())
        || (!a.listen.is_empty() && !b.connect.is_empty())
        || (!b.listen.is_empty() && !a.connect.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_tcp_with_an_address_and_a_port() {
        assert!(check_endpoint("tcp/10.0.0.1:7447").is_ok());
        assert!(check_endpoint("tcp/[::]:7447").is_ok());
        assert!(check_endpoint("tcp/nuc.local:0").is_ok());
        assert!(
            check_endpoint("udp/10.0.0.1:7447")
                .unwrap_err()
                .contains("TCP only")
        );
        assert!(
            check_endpoint("10.0.0.1:7447")
                .unwrap_err()
                .contains("no protocol")
        );
        assert!(
            check_endpoint("tcp/10.0.0.1")
                .unwrap_err()
                .contains("no port")
        );
        assert!(
            check_endpoint("tcp/10.0.0.1:70000")
                .unwrap_err()
                .contains("not a port")
        );
        assert!(
            check_endpoint("tcp/:7447")
                .unwrap_err()
                .contains("no address")
        );
    }

    #[test]
    fn hosts_meet_by_discovery_or_by_one_listening_where_the_other_connects() {
        let disc = BridgeSpec::default();
        let listen = BridgeSpec {
            listen: vec!["tcp/0.0.0.0:7447".into()],
            connect: vec![],
        };
        let connect = BridgeSpec {
            listen: vec![],
            connect: vec!["tcp/10.0.0.1:7447".into()],
        };
        assert!(hosts_meet(&disc, &disc));
        assert!(hosts_meet(&listen, &connect));
        assert!(hosts_meet(&connect, &listen));
        assert!(!hosts_meet(&listen, &listen));
        assert!(!hosts_meet(&connect, &connect));
        assert!(!hosts_meet(&listen, &disc));
    }

    #[test]
    fn images_and_clouds_are_latest_only_the_rest_reliable() {
        for k in Kind::ALL {
            let want = if matches!(k, Kind::Rgbd | Kind::PointCloud) {
                Qos::Latest
            } else {
                Qos::Reliable
            };
            assert_eq!(Qos::of(k), want, "{k:?}");
        }
    }
}
