//! nqr-tools: the offline tools for farm datasets (docs/dataset.md), for the people who
//! train, adapt and evaluate N-QR; not shipped on robots.
//!
//! `eval` runs the whole Rust pipeline on a farm and scores it like `nqr-train eval`;
//! `dataset_info`, `normalize_labelled` and `align_farm` check a farm, cut its labelled
//! rafts as training does, and show what the alignment finds.

pub mod eval;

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
    use nqr_vision::{align, camera};

    let farm = nqr_core::dataset::Farm::open(data)?;
    let grid = farm.grid();
    let mut lenses = align::Lenses::default();
    let mut n = 0;
    for dir in ["seeding", "growing"] {
        std::fs::create_dir_all(out.join(dir)).map_err(|e| nqr_core::Error::Io {
            path: out.join(dir),
            error: e,
        })?;
    }
    for lab in farm.seeding_labels()? {
        let lens = lenses.get(&farm, &lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        let h = align::raft_from_label_vertices(lens, &lab.vertices, &grid)?;
        let raft = align::normalize(&img, lens, &h, &grid, cell_px)?;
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
        let lens = lenses.get(&farm, &lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        for r in &lab.rafts {
            let h = align::raft_from_label_vertices(lens, &r.vertices, &grid)?;
            let raft = align::normalize(&img, lens, &h, &grid, cell_px)?;
            let name = format!("{}_{}_c{}.png", lab.robot, r.slot, lab.capture);
            camera::write_image(&out.join("growing").join(name), &raft)?;
            n += 1;
        }
    }
    Ok(n)
}

/// Align every seeding image and the first `bench_captures` captures of every grower
/// (farm.json order) with the exported networks (`models`), as a robot would: images
/// and calibration only, no labels. Per image, the rafts found with their corners,
/// fitted grid vertices (raw pixels) and confidence, or the reason a raft was rejected.
pub fn align_farm(
    data: &Path,
    models: &Path,
    limit: Option<usize>,
    bench_captures: usize,
) -> anyhow::Result<serde_json::Value> {
    use nqr_core::dataset::Role;
    use nqr_vision::align::{Aligner, Lenses};
    use nqr_vision::models::Manifest;
    use nqr_vision::{camera, runtime};

    let farm = nqr_core::dataset::Farm::open(data)?;
    let rt = runtime::init(None)?;
    let mut aligner = Aligner::open(rt, &Manifest::load(models)?, &farm.grid(), 2)?;
    let mut lenses = Lenses::default();
    let seeders: std::collections::HashSet<&str> =
        farm.robots(Role::Seeder).map(|r| r.name.as_str()).collect();
    let mut seen: std::collections::HashMap<&str, usize> = Default::default();
    let mut images: Vec<(String, String, bool)> = Vec::new();
    for c in &farm.meta.captures {
        let seeding = seeders.contains(c.robot.as_str());
        let n = seen.entry(c.robot.as_str()).or_default();
        if seeding || *n < bench_captures {
            images.push((c.image.clone(), c.robot.clone(), seeding));
        }
        *n += 1;
    }
    // Seeding images first, as before: `limit` cuts bench images last.
    images.sort_by_key(|(_, _, seeding)| !seeding);
    if let Some(n) = limit {
        images.truncate(n);
    }
    let mut out = serde_json::Map::new();
    for (image, robot, seeding) in images {
        let img = camera::read_image(&farm.root.join(&image))?;
        let fits = aligner.align(&img, lenses.get(&farm, &robot)?, seeding)?;
        let list: Vec<serde_json::Value> = fits
            .iter()
            .map(|f| {
                serde_json::json!({
                    "corners": f.corners.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
                    "vertices": f.vertices.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
                    "score": f.score,
                    "reason": f.reason,
                })
            })
            .collect();
        out.insert(image, serde_json::Value::Array(list));
    }
    Ok(serde_json::Value::Object(out))
}
