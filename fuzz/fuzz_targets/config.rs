//! The config loaders on any text: `GrowerConfig::load` and `SeederConfig::load` read a
//! file and either return a checked config or an error naming the file, never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::io::Write;

fuzz_target!(|data: &[u8]| {
    let mut f = tempfile::NamedTempFile::new_in("/dev/shm").unwrap();
    f.write_all(data).unwrap();
    let path = f.path();
    if let Ok(g) = nqr_grower::GrowerConfig::load(path, &nqr_grower::Overrides::default()) {
        // What loads is valid: the checks the daemon runs next must not panic either.
        g.validate().unwrap();
        let _ = g.network.password();
    }
    if let Ok(s) = nqr_seeder::SeederConfig::load(path) {
        s.validate().unwrap();
        let _ = s.policy.core();
    }
});
