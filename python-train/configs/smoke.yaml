# CI's smoke run (a few minutes): train -> export -> parity on a tiny farm. Not for use.
seed: 0
data:
  border: 0.375
  train:
    - {preset: paper, growers: 3, seed: 7, captures: 1}
models:
  box: {widths: [12, 24, 48], box_scale: 4, steps: 4, batch: 2}
  vertex_S: {widths: [10, 20, 40], crop_ppc: 24, steps: 4, batch: 2}
  vertex_G: {widths: [10, 20, 40], crop_ppc: 12, steps: 4, batch: 2}
  seeds: {widths: [16, 32, 64], density: true, cell_px: 64, window: 128, per_raft: 2, max_rafts: 4, steps: 4, batch: 2}
  seed_count: {width: 4, max_rafts: 2, candidate_threshold: 0.001, steps: 4, batch: 8}  # untrained seeds: faint peaks
  plants: {width: 8, context: true, cell_px: 40, captures: 1, steps: 4, batch: 2}
  matching: {captures: 1, steps: 4, batch: 8}
  ablation: {captures: 1, patches: [2], dims: [4], steps: 3}
