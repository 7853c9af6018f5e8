//! nqr-grower: the daemon of the grower robots (Pi-class ARM boards), one per bench.
//!
//! `config` is `/etc/nqr/grower.toml`; `daemon::run` is the whole daemon (watch the
//! camera directory, align and encode with nqr-core, talk to seeders over Zenoh);
//! `status` is its health at a glance, from the status file; `layout` measures the
//! bench's slot centres from a capture.

pub mod config;
pub mod daemon;
pub mod encode;
pub mod journal;
pub mod layout;
pub mod status;

pub use config::{GrowerConfig, Overrides};
