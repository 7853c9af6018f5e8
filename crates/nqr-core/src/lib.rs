//! N-QR core: what every robot of the farm shares.
//!
//! Modules follow the data: the camera and the alignment of rafts (`camera`,
//! `align`), the exported models (`models`) and encoding (`encode`), multi-pass
//! distance ensembling (`ensemble`), the transmission policy (`policy`), codes on
//! the wire (`quant`), the raft grid's geometry, the farm dataset format,
//! configuration, and the ONNX Runtime set-up. Growth analysis builds on these.

pub mod acl;
pub mod align;
pub mod camera;
pub mod config;
pub mod dataset;
pub mod encode;
pub mod ensemble;
pub mod error;
pub mod grid;
pub mod growth;
pub mod health;
pub mod link;
pub mod locations;
pub mod logging;
pub mod models;
pub mod pipeline;
pub mod policy;
pub mod protocol;
pub mod quant;
pub mod runtime;
pub mod watch;

pub use error::{Error, Result};
pub use grid::RaftGrid;
