//! nqr-seeder: the matcher daemon of the seeder desktops.
//!
//! For now this crate holds the daemon's configuration and the dataset tools; the
//! matcher, the transmission policy and the Zenoh side build on them.

pub mod config;

pub use config::SeederConfig;

use std::path::Path;

/// Open a farm dataset and count what it holds (checks every label on the way).
pub fn dataset_info(dir: &Path) -> nqr_core::Result<nqr_core::dataset::Summary> {
    nqr_core::dataset::Farm::open(dir)?.summary()
}
