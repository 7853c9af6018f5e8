//! nqr-grower: the daemon of the grower robots (Pi-class ARM boards), one per bench.
//!
//! For now this crate holds the daemon's configuration; the capture loop, the
//! pipeline and the Zenoh publisher build on it.

pub mod config;

pub use config::{GrowerConfig, Overrides};
