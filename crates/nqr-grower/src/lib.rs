//! nqr-grower: the daemon of the grower robots (Pi-class ARM boards), one per bench.
//!
//! `config` is `/etc/nqr/grower.toml`; `daemon::run` is the whole daemon (watch the
//! camera directory, align and encode with nqr-core, talk to seeders over Zenoh);
//! `status` is its health at a glance, from the status file.

pub mod config;
pub mod daemon;
pub mod encode;
pub mod journal;
pub mod status;

pub use config::{GrowerConfig, Overrides};
