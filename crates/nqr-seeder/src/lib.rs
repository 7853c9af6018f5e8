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

/// Cut every labelled raft of a farm with its labelled grid into normalized raft images
/// (`OUT/seeding/<seeder>_<n>.png`, `OUT/growing/<grower>_<slot>_c<capture>.png`), the way
/// training rafts are cut. Returns how many were written.
pub fn normalize_labelled(
    data: &Path,
    out: &Path,
    cell_px: u32,
    captures: u32,
) -> nqr_core::Result<usize> {
    use nqr_core::{align, camera};

    let farm = nqr_core::dataset::Farm::open(data)?;
    let grid = farm.grid();
    let lens_of =
        |robot: &str| -> nqr_core::Result<camera::Lens> { camera::Lens::new(&farm.camera(robot)?) };
    let mut n = 0;
    for dir in ["seeding", "growing"] {
        std::fs::create_dir_all(out.join(dir)).map_err(|e| nqr_core::Error::Io {
            path: out.join(dir),
            source: e,
        })?;
    }
    for lab in farm.seeding_labels()? {
        let lens = lens_of(&lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        let h = align::raft_from_label_vertices(&lens, &lab.vertices, &grid)?;
        let raft = align::normalize(&img, &lens, &h, &grid, cell_px)?;
        camera::write_image(
            &out.join("seeding")
                .join(format!("{}.png", lab.raft.replace('/', "_"))),
            &raft,
        )?;
        n += 1;
    }
    for lab in farm.growing_labels()? {
        if lab.capture >= captures {
            continue;
        }
        let lens = lens_of(&lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        for r in &lab.rafts {
            let h = align::raft_from_label_vertices(&lens, &r.vertices, &grid)?;
            let raft = align::normalize(&img, &lens, &h, &grid, cell_px)?;
            let name = format!("{}_{}_c{}.png", lab.robot, r.slot, lab.capture);
            camera::write_image(&out.join("growing").join(name), &raft)?;
            n += 1;
        }
    }
    Ok(n)
}
