//! nqr-seeder: the matcher daemon of the seeder desktops.
//!
//! For now this crate holds the daemon's configuration and the offline tools
//! (`dataset-info`, `normalize`, `align`, `eval`); the Zenoh side builds on them.

pub mod config;
pub mod eval;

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

/// Align every seeding image and every first bench capture of a farm with the exported
/// networks (`models`), as a robot would: images and calibration only. Per image, the
/// rafts found with their corners, fitted grid vertices (raw pixels) and confidence, or
/// the reason a raft was rejected.
pub fn align_farm(
    data: &Path,
    models: &Path,
    limit: Option<usize>,
) -> anyhow::Result<serde_json::Value> {
    use nqr_core::align::{self, AlignConf, CropGeometry};
    use nqr_core::models::{Manifest, Model};
    use nqr_core::{camera, runtime};

    let farm = nqr_core::dataset::Farm::open(data)?;
    let grid = farm.grid();
    let rt = runtime::init(None)?;
    let manifest = Manifest::load(models)?;
    let open = |f: &str| Model::open(rt, &manifest, f, "image", "heatmaps", 2);
    let (mut boxes, mut vs, mut vg) = (
        open("box.onnx")?,
        open("vertex_S.onnx")?,
        open("vertex_G.onnx")?,
    );
    let meta = |f: &str, k: &str| -> anyhow::Result<serde_json::Value> {
        manifest
            .entry(f)?
            .meta
            .get(k)
            .cloned()
            .ok_or_else(|| anyhow::anyhow!("{f}: manifest has no {k}"))
    };
    let conf = AlignConf {
        box_scale: meta("box.onnx", "box_scale")?.as_u64().unwrap_or(4) as u32,
        ..Default::default()
    };
    let border = meta("box.onnx", "border")?.as_f64().unwrap_or(0.375);
    let geo = |f: &str| -> anyhow::Result<CropGeometry> {
        Ok(CropGeometry {
            rows: grid.rows,
            cols: grid.cols,
            ppc: meta(f, "crop_ppc")?.as_u64().unwrap_or(12) as u32,
            margin: 1.0,
        })
    };
    let (geo_s, geo_g) = (geo("vertex_S.onnx")?, geo("vertex_G.onnx")?);
    let mut images: Vec<(String, String, bool)> = farm
        .seeding_labels()?
        .into_iter()
        .map(|l| (l.image, l.robot, true))
        .collect();
    images.extend(
        farm.growing_labels()?
            .into_iter()
            .filter(|l| l.capture == 0)
            .map(|l| (l.image, l.robot, false)),
    );
    if let Some(n) = limit {
        images.truncate(n);
    }
    let mut out = serde_json::Map::new();
    for (image, robot, seeding) in images {
        let mut lens = camera::Lens::new(&farm.camera(&robot)?)?;
        let img = camera::read_image(&farm.root.join(&image))?;
        let (vm, g, max) = if seeding {
            (&mut vs, &geo_s, 1)
        } else {
            (&mut vg, &geo_g, 10)
        };
        let fits = align::align_image(&img, &mut lens, &mut boxes, vm, g, border, &conf, max)?;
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
