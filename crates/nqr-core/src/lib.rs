//! N-QR core: what every robot of the farm shares.
//!
//! Modules follow the data: the raft grid's geometry, the farm dataset format the
//! simulator (and a real farm's export) writes, configuration loading, and the ONNX
//! Runtime set-up, multi-pass distance ensembling and the transmission policy.
//! The alignment, embedding and growth stages build on these.

pub mod align;
pub mod camera;
pub mod config;
pub mod dataset;
pub mod encode;
pub mod ensemble;
pub mod error;
pub mod grid;
pub mod locations;
pub mod models;
pub mod policy;
pub mod quant;
pub mod runtime;

pub use error::{Error, Result};
pub use grid::RaftGrid;
