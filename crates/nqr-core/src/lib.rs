//! N-QR core: the logic every robot and tool shares, with no OpenCV, ONNX Runtime,
//! Zenoh or tokio.
//!
//! The raft grid's geometry (`grid`), where each pass samples its patches
//! (`locations`), multi-pass distance ensembling (`ensemble`), the transmission policy
//! (`policy`), codes and messages on the wire (`quant`, `protocol`), the alignment
//! alarm and figures over possibly empty sets (`health`), matching by seeds against
//! plants (`seedplant`), the farm dataset format
//! (`dataset`) and the error type. The pipeline that runs the networks is
//! `nqr-vision`; the daemons' shared plumbing is `nqr-node`.

pub mod dataset;
pub mod ensemble;
pub mod error;
pub mod grid;
pub mod health;
pub mod locations;
pub mod policy;
pub mod protocol;
pub mod quant;
pub mod seedplant;

pub use error::{Error, Result};
pub use grid::RaftGrid;
