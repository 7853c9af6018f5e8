//! N-QR node: what the grower and seeder daemons share around the pipeline.
//!
//! Zenoh sessions (`link`) and the router's access rules (`acl`), the network
//! configuration and TOML loading (`config`), logging and the status file (`logging`),
//! and watching a camera directory for new captures (`watch`).

pub mod acl;
pub mod config;
pub mod link;
pub mod logging;
pub mod watch;
