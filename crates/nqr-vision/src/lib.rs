//! N-QR vision: from a camera image to raft codes, growth and seeds.
//!
//! The camera (`camera`: undistortion, image loading), the alignment of rafts
//! (`align`: box network peaks to rafts, vertex fitting, normalization), the exported
//! models and ONNX Runtime (`models`, `runtime`), the matching network's features and
//! codes (`encode`), the per-image pipeline with its stage timings (`pipeline`),
//! growth measurement (`growth`), the seed detector (`seeds`) and both sides of
//! seed-plant matching (`seedplant`).

pub mod align;
pub mod camera;
pub mod encode;
pub mod growth;
pub mod models;
pub mod pipeline;
pub mod runtime;
pub mod seedplant;
pub mod seeds;
