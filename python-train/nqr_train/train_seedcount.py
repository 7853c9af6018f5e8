"""Training the seed counter (models/keypoints.py `SeedCounter`) on the seed detector's own peaks.

Samples: every candidate peak (at the counter's threshold) of the detector on
ground-truth normalized seeding rafts, cut as `seeds.crops` cuts them at run time,
labelled with the true seeds it owns (`seeds.true_counts`). Peaks over one seed are
~87% of all; only a share `keep_single` of them is kept (memory: ~2.9 kB a crop), and
those kept weigh 1 / keep_single in the loss, so the classes keep their true odds.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from torch.nn import functional as nnf
from tqdm import tqdm

from . import align, seeds
from .dataset import DatasetError, Farm
from .evaluate import seeding_rafts, true_seeds
from .models.keypoints import KeypointNet, SeedCounter
from .train_matching import one_cycle


def detector(run: Path, onnx_path: str | None) -> Callable[[np.ndarray], np.ndarray]:
    """The seed detector the counter learns to read: the run's own `seeds.pt` when it has
    one (trained in the same run), else the ONNX file `onnx_path` (the config's `detector`)."""
    ck = run / "seeds.pt"
    if ck.exists():
        c = torch.load(ck, map_location="cpu", weights_only=False)
        net = KeypointNet(tuple(c["conf"]["widths"]), c["conf"]["heatmaps"], bool(c["conf"].get("density")))
        net.load_state_dict(c["state"])
        net.eval()

        def run_torch(x: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return net(torch.from_numpy(np.ascontiguousarray(x, np.float32))).numpy()

        return run_torch
    if not onnx_path:
        raise DatasetError(f"{run}: no seeds.pt; train `seeds` in this run or give seed_count a `detector` ONNX file")
    if not Path(onnx_path).exists():
        raise DatasetError(f"{onnx_path}: seed detector not found (seed_count's `detector`)")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    s = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
    return lambda x: s.run(["heatmaps"], {"image": np.ascontiguousarray(x, np.float32)})[0]


def count_samples(dirs: list[Path], detect, cell_px: int, max_rafts: int, threshold: float, keep_single: float,
                  seed: int, progress: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(crops [N x CROP x CROP x 5] float16, labels [N], weights [N]) of the farms' first `max_rafts` seeding rafts."""
    rng = np.random.default_rng(seed)
    xs, ys, ws = [], [], []
    for d in dirs:
        farm = Farm.open(d)
        for lab, raft in tqdm(seeding_rafts(farm, cell_px, max_rafts), total=min(max_rafts, len(farm.seeding_labels())),
                              desc=f"count samples {Path(d).name}", disable=not progress, mininterval=5):  # fmt: skip
            out = detect(raft[None])[0]
            if out.shape[0] <= 3:
                raise DatasetError("the seed counter reads the detector's density channel: train seeds with density")
            _, rc = align.decode(out, 0, 1, threshold)
            if len(rc) == 0:
                continue
            labels = seeds.true_counts(seeds.owners(rc, out.shape[1:]), true_seeds(lab, cell_px), len(rc))
            keep = (labels != 1) | (rng.random(len(rc)) < keep_single)
            xs.append(seeds.crops(raft, out, rc[keep]).astype(np.float16))
            ys.append(labels[keep])
            ws.append(np.where(labels[keep] == 1, 1.0 / keep_single, 1.0).astype(np.float32))
    if not xs:
        raise DatasetError(f"{[str(d) for d in dirs]}: no seed detector peaks to count")
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)


def train(x: np.ndarray, y: np.ndarray, w: np.ndarray, width: int, steps: int, batch: int, lr: float, seed: int,
          log: Path | None = None) -> tuple[SeedCounter, float]:  # fmt: skip
    """Weighted cross-entropy, with the crops turned by multiples of 90° and mirrored
    (seeds lie at any angle, the hole is round)."""
    torch.manual_seed(seed)
    torch.set_num_threads(2)
    rng = np.random.default_rng(seed)
    net = SeedCounter(width, seeds.MAX_COUNT)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = one_cycle(opt, lr, steps)
    xt, yt, wt = torch.from_numpy(x), torch.from_numpy(y.astype(np.int64)), torch.from_numpy(w)
    history, t0 = [], time.time()
    net.train()
    bar = tqdm(range(steps), desc="seed_count", mininterval=5)
    for step in bar:
        idx = torch.from_numpy(rng.integers(0, len(yt), batch))
        xb = torch.rot90(xt[idx].float(), int(rng.integers(4)), (1, 2))
        if rng.random() < 0.5:
            xb = torch.flip(xb, (2,))
        loss = (nnf.cross_entropy(net(xb.contiguous()), yt[idx], reduction="none") * wt[idx]).sum() / wt[idx].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append((step, loss.item()))
        if step % 25 == 0:
            bar.set_postfix(loss=f"{loss.item():.3f}")
    seconds = time.time() - t0
    if log:
        log.write_text(json.dumps({"seconds": seconds, "history": history}) + "\n")
    return net.eval(), seconds
