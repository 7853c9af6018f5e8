//! nqr-seeder: the matcher daemon of the seeder desktops, and what the farm's operator
//! runs beside it.
//!
//! `daemon::run` is the daemon (Zenoh, the encoding thread, and the `matcher` with its
//! SQLite `store`); `credentials` makes the robots' passwords and the router's access
//! rules; `growth` is the seed-growth report, from the seeder's database or a farm
//! directory; `rafts` is the farm at a glance, from the database and the status. The offline tools for farm datasets are `nqr-tools`.

pub mod config;
pub mod credentials;
pub mod daemon;
pub mod growth;
pub mod matcher;
pub mod page;
pub mod rafts;
pub mod store;

pub use config::SeederConfig;
