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

/// The networks of the sides asked for, loaded once.
pub struct SeedPlant {
    seeds: SeedDetector,
    /// The grow side's plant pixels, as the growers take them (None: seeding side only).
    plants: Option<Plants>,
}

/// A `PlantCover` with what it runs.
enum Plants {
    Network(PlantNet),
    SoilContrast,
}

impl SeedPlant {
    /// The seed detector, and for the grow side taken by `cover` (None: the seeding side
    /// only, which is all a seeder runs) the plant network when that cover needs it.
    /// None when the manifest lacks seeds.onnx, or the plants.onnx the cover needs.
    pub fn open_if_listed(
        rt: &Runtime,
        manifest: &Manifest,
        threads: usize,
        cover: Option<PlantCover>,
    ) -> anyhow::Result<Option<Self>> {
        if manifest.entry("seeds.onnx").is_err() {
            return Ok(None);
        }
        let plants = match cover {
            Some(PlantCover::Network) if !PlantNet::listed(manifest) => return Ok(None),
            Some(PlantCover::Network) => {
                Some(Plants::Network(PlantNet::open(rt, manifest, threads)?))
            }
            Some(PlantCover::SoilContrast) => Some(Plants::SoilContrast),
            None => None,
        };
        Ok(Some(Self {
            seeds: SeedDetector::open(rt, manifest, threads)?,
            plants,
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
        let mask = match self.plants.as_mut() {
            Some(Plants::Network(net)) => net.segment(&raft, grid)?.mask,
            Some(Plants::SoilContrast) => {
                growth::soil_contrast_mask(&raft, growth::CELL_PX as usize)?
            }
            None => anyhow::bail!("seed-plant matching was opened for its seeding side only"),
        };
        let shares = growth::subpatch_shares(&mask, grid, growth::CELL_PX as usize)?;
        let p = seedplant::plant_pattern(&shares, grid);
        Ok((shares, p))
    }
}
