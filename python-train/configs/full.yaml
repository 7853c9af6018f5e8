# The committed models: `nqr-train train --config python-train/configs/full.yaml --out runs/full`
# (docs/models.md). Two 100-grower `paper` farms, seeds 11 and 12; every evaluation
# farm uses other seeds (1000-1005).
seed: 0
data:
  border: 0.375  # foam border around the grid, in cells (the farm's raft design)
  train:
    - {preset: paper, growers: 100, seed: 11, captures: 2}
    - {preset: paper, growers: 100, seed: 12, captures: 2}
models:
  box:  # bench and seeding images, undistorted and downscaled by box_scale (bench: 320 x 180)
    widths: [12, 24, 48]
    box_scale: 4
    steps: 3000
    batch: 8
    lr: 0.003
  vertex_S:  # seeding rafts: crop at 24 px per cell
    widths: [10, 20, 40]
    crop_ppc: 24
    corner_jitter_px: 6.0  # simulated BBox error (seeding images have 64 px per cell)
    copies: 1
    steps: 1200
    batch: 8
    lr: 0.003
  vertex_G:  # grow rafts: crop at 12 px per cell (the grower's budget)
    widths: [10, 20, 40]
    crop_ppc: 12
    corner_jitter_px: 3.0  # grower images have 24 px per cell
    copies: 2
    steps: 1500
    batch: 16
    lr: 0.003
  seeds:  # seed detector on normalized seeding rafts at 64 px per cell
    widths: [32, 32, 64]  # 16 at full detail missed more dark seeds in the hole (docs/results.md)
    density: true  # a seeds-per-pixel channel that counts seeds landed on one another
    cell_px: 64
    window: 128
    per_raft: 8
    max_rafts: 500
    steps: 8000  # recall on dark seeds was still rising at 4500
    batch: 16
    lr: 0.003
  seed_count:  # a second look at each candidate seed peak: how many seeds (0-4) it stands for
    data:  # the shared farms and two more (seeding images are what it needs: one bench capture)
      - {preset: paper, growers: 100, seed: 11, captures: 2}
      - {preset: paper, growers: 100, seed: 12, captures: 2}
      - {preset: paper, growers: 100, seed: 14, captures: 1}
      - {preset: paper, growers: 100, seed: 15, captures: 1}
    detector: models/seeds.onnx  # the detector whose peaks it counts, when the run trains no seeds.pt
    candidate_threshold: 0.25  # below the detector's 0.4: a count of 0 drops a false peak
    width: 16
    max_rafts: 500
    keep_single: 0.3  # share of one-seed peaks kept (they weigh 1 / 0.3)
    steps: 18000  # 6000 on the first two farms: recall 0.6 / 0.4 lower on farms 1003 / 1002
    batch: 128
    lr: 0.003
  plants:  # plant-pixel network on grow rafts normalized at 40 px per cell (growth measurement)
    data:  # whole capture series (ages 10-15 days) with plant masks, not the shared farms' first two captures
      - {preset: paper, growers: 40, seed: 13, captures: 6, set: ["plant_masks=true"]}
    width: 16
    context: true
    cell_px: 40
    captures: 6
    steps: 4000
    batch: 16
    lr: 0.02  # 0.003 underfits: sub-patch cover 0.05 too low on green crops (docs/models.md)
  matching:  # Φ_S and Φ_G on ground-truth-aligned rafts (docs/models.md)
    captures: 2
    steps: 1500
    batch: 32
    model: {}
  ablation:  # Table II's P and F rows: ensembler heads on the frozen encoders of matching.pt
    captures: 2
    patches: [1, 2, 4]
    dims: [1, 2, 4]
    steps: 600
