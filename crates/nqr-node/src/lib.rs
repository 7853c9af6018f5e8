//! N-QR node: what the grower and seeder daemons share around the pipeline.
//!
//! Zenoh sessions (`link`) and the router's access rules (`acl`), the network
//! configuration and TOML loading (`config`), logging and the status file (`logging`),
//! watching a camera directory for new captures (`watch`), and stopping a daemon's
//! tasks by signal and awaiting them (`shutdown`), and where state of another model
//! set is kept (`aside`).

pub mod acl;
pub mod aside;
pub mod config;
pub mod link;
pub mod logging;
pub mod shutdown;
pub mod watch;
