//! dexflow runtime: graph files, operator hosts on iceoryx2, bounded-latency scheduling and the
//! supervisor that runs one process per node.
#![deny(missing_docs)]

pub mod catalog;
pub mod clock;
pub mod control;
pub mod crossing;
pub mod events;
pub mod graph;
pub mod histogram;
pub mod host;
pub mod launch;
pub mod node_main;
pub mod operator;
pub mod port;
pub mod record;
pub mod rt;
pub mod stats;
pub mod supervisor;
pub mod swap;
pub mod watch;
