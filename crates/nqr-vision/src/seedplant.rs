//! The two sides of seed-plant matching (`nqr_core::seedplant`) on aligned rafts: the
//! seed detector on a seeding raft, the grow raft's plant pixels as its grower takes
//! them (the plant-pixel network or soil contrast) for the shares it publishes at its
//! first capture.

use nalgebra::Matrix3;
use opencv::core::Mat;

use crate::align;
use crate::camera::Lens;
use crate::growth::{self, PlantCover, PlantNet};
use crate::models::Manifest;
use crate::runtime::Runtime;
use crate::seeds::{SeedDetector, Seeds};
use nqr_core::RaftGrid;
use nqr_core::seedplant::{self, Pattern};

/// The networks of both sides, loaded once.
pub struct SeedPlant {
    seeds: SeedDetector,
    plants: PlantNet,
    /// Where the grow side's plant pixels come from, as the growers are configured.
    pub cover: PlantCover,
}

impl SeedPlant {
    /// Both networks when the manifest lists `seeds.onnx` and `plants.onnx`; None otherwise.
    pub fn open_if_listed(
        rt: &Runtime,
        manifest: &Manifest,
        threads: usize,
    ) -> anyhow::Result<Option<Self>> {
        if manifest.entry("seeds.onnx").is_err() || !PlantNet::listed(manifest) {
            return Ok(None);
        }
        Ok(Some(Self {
            seeds: SeedDetector::open(rt, manifest, threads)?,
            plants: PlantNet::open(rt, manifest, threads)?,
            cover: PlantCover::Network,
        }))
    }

    /// The seeding raft's seeds (u, v, raft frame) and their pattern (None: no seeds found).
    pub fn seeding(
        &mut self,
        img: &Mat,
        lens: &Lens,
        h: &Matrix3<f64>,
        grid: &RaftGrid,
    ) -> anyhow::Result<(Seeds, Option<Pattern>)> {
        let px = self.seeds.cell_px;
        let raft = align::normalize(img, lens, h, grid, px)?;
        let seeds: Seeds = self
            .seeds
            .points(&raft)?
            .into_iter()
            .map(|(x, y)| ((x + 0.5) / f64::from(px), (y + 0.5) / f64::from(px)))
            .collect();
        let p = seedplant::seed_pattern(&seeds, grid);
        Ok((seeds, p))
    }

    /// The grow raft's plant shares as its grower publishes them at its first capture,
    /// and their pattern (None: no plants, or plants everywhere).
    pub fn growing(
        &mut self,
        img: &Mat,
        lens: &Lens,
        h: &Matrix3<f64>,
        grid: &RaftGrid,
    ) -> anyhow::Result<(Vec<f32>, Option<Pattern>)> {
        let raft = align::normalize(img, lens, h, grid, growth::CELL_PX)?;
        let mask = match self.cover {
            PlantCover::Network => self.plants.segment(&raft, grid)?.mask,
            PlantCover::SoilContrast => {
                growth::soil_contrast_mask(&raft, growth::CELL_PX as usize)?
            }
        };
        let shares = growth::subpatch_shares(&mask, grid, growth::CELL_PX as usize)?;
        let p = seedplant::plant_pattern(&shares, grid);
        Ok((shares, p))
    }
}
