# Domain-randomized alignment and matching networks (docs/models.md, "Any farm"):
# `nqr-train train --config python-train/configs/wild.yaml --out runs/wild`.
# Two `wild` farms: every style family of sim/style.py but the held-out ones, which
# this config promises never to train on (`held_out: true` makes train refuse a farm
# that shows one). Their zero-shot figures are scored on `heldout` farms (seeds 3000+).
seed: 0
data:
  border: 0.375
  held_out: true
  train:
    - {preset: wild, growers: 100, seed: 21, captures: 2}
    - {preset: wild, growers: 100, seed: 22, captures: 2}
models:
  box:
    widths: [12, 24, 48]
    box_scale: 4
    invert: 0.3  # share of images turned negative: walls darker than the soil too (augment.invert)
    steps: 3000
    batch: 8
    lr: 0.003
  vertex_S:
    widths: [10, 20, 40]
    invert: 0.3
    crop_ppc: 24
    corner_jitter_px: 6.0
    copies: 1
    steps: 1200
    batch: 8
    lr: 0.003
  vertex_G:
    widths: [10, 20, 40]
    invert: 0.3
    crop_ppc: 12
    corner_jitter_px: 3.0
    copies: 1
    steps: 1500
    batch: 16
    lr: 0.003
  matching:
    captures: 2
    steps: 1500
    batch: 32
    model: {}
  seeds:  # seed detector, colour-randomized: the seeding side of seed-plant matching
    widths: [32, 32, 64]
    density: true
    cell_px: 64
    window: 128
    per_raft: 8
    max_rafts: 500
    recolour: 0.7  # share of windows hue-rotated (augment.recolour)
    steps: 4000
    batch: 16
    lr: 0.003
  plants:  # plant cover per sub-patch, colour-randomized: the growing side of seed-plant matching
    # (6000 steps on a 6-capture wild farm with plant masks did worse: docs/results.md)
    width: 16
    context: true
    cell_px: 40
    captures: 2
    recolour: 0.7
    steps: 3000
    batch: 16
    lr: 0.02
