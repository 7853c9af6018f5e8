"""The matching networks Φ_S / Φ_G (paper §III-D): a patch encoder and an ensembler.

A patch is one cell of a normalized raft image. The patch encoder (a small ResNet)
turns each cell into a feature once; for a pass, the ensembler takes the features
of the P cells at that pass's locations, stacked in location order, through a
fully connected network into one L2-normalized raft embedding of F floats.
Seeding and growing rafts look different, so each side has its own weights.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as nnf

default_conf = {
    "patch_px": 32,  # cell size of the normalized raft image
    "widths": (16, 32, 64),  # stem width, then ResNet stages that each halve the resolution
    "stem_stride": 2,  # stem does the first halving: 4.0 vs 7.2 MFLOP per cell, as accurate (docs/results.md)
    "patch_dim": 64,  # patch feature size
    "patches": 22,  # P, the paper's best (Table II)
    "hidden": 256,  # ensembler hidden width
    "dims": (16, 128),  # F: one ensembler head per embedding size (paper eq. 15)
}


class Block(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.b1 = nn.BatchNorm2d(cout)
        self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.b2 = nn.BatchNorm2d(cout)
        self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = nnf.relu(self.b1(self.c1(x)))
        return nnf.relu(self.b2(self.c2(y)) + self.skip(x))


class PatchEncoder(nn.Module):
    """cells [N x 3 x px x px] float (per-raft standardized) -> features [N x patch_dim].

    The last map is flattened, not pooled: where a seed or plant sits inside the
    cell is the signal, so position must survive.
    """

    def __init__(self, conf: dict):
        super().__init__()
        w, stride = tuple(conf["widths"]), conf["stem_stride"]
        self.stem = nn.Sequential(nn.Conv2d(3, w[0], 3, stride, 1, bias=False), nn.BatchNorm2d(w[0]), nn.ReLU())
        # Stride-1 stem: one stage per width (16->16, 16->32, 32->64); stride-2 stem: one fewer.
        pairs = list(zip((w[0],) + w[:-1], w, strict=True)) if stride == 1 else list(zip(w[:-1], w[1:], strict=True))
        self.blocks = nn.Sequential(*[Block(a, b, 2) for a, b in pairs])
        side = conf["patch_px"] // (stride * 2 ** len(pairs))
        self.head = nn.Linear(w[-1] * side * side, conf["patch_dim"])

    def forward(self, x):
        return self.head(self.blocks(self.stem(x)).flatten(1))


class Ensembler(nn.Module):
    """patch features [B x P x patch_dim] in location order -> embedding [B x F], unit norm.

    Only F >= 4 is normalized: a unit vector of 1 or 2 floats keeps only a sign or
    an angle (those sizes exist only for the paper's ablation).
    """

    def __init__(self, conf: dict, dim: int):
        super().__init__()
        p, d = conf["patches"], conf["patch_dim"]
        self.normalized = dim >= 4
        self.net = nn.Sequential(nn.Linear(p * d, conf["hidden"]), nn.ReLU(), nn.Linear(conf["hidden"], dim))

    def forward(self, feats):
        y = self.net(feats.flatten(1))
        return nnf.normalize(y, dim=1) if self.normalized else y


class Side(nn.Module):
    """One robot side (seeding or growing): patch encoder plus one ensembler per F."""

    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = {**default_conf, **(conf or {})}
        self.encoder = PatchEncoder(self.conf)
        self.ensemblers = nn.ModuleDict({str(f): Ensembler(self.conf, f) for f in self.conf["dims"]})
        # NHWC convolutions: ~1.5x faster fwd+bwd on this CPU (0.33 s -> 0.22 s for 704 patches).
        self.encoder.to(memory_format=torch.channels_last)

    def patch_features(self, cells):
        return self.encoder(cells.contiguous(memory_format=torch.channels_last))

    def raft_features(self, rafts, rows: int, cols: int):
        """Normalized rafts [B x H x W x 3] (uint8 or float 0..255) -> features of every cell [B x rows*cols x D]."""
        c = cells(standardize(rafts), rows, cols)
        return self.patch_features(c.flatten(0, 1)).view(c.shape[0], c.shape[1], -1)

    def embed(self, feats, dim: int):
        return self.ensemblers[str(dim)](feats)


def standardize(rafts: torch.Tensor) -> torch.Tensor:
    """uint8 BGR rafts [B x H x W x 3] -> float [B x 3 x H x W], zero mean and unit std per raft and channel.

    Per-raft statistics remove the camera's white balance, the grow-light tint and
    the month's lighting drift before the network sees the raft.
    """
    x = rafts.permute(0, 3, 1, 2).float()
    mean = x.mean((2, 3), keepdim=True)
    std = x.std((2, 3), keepdim=True) + 1.0
    return (x - mean) / std


def cells(x: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """[B x C x rows*px x cols*px] -> [B x rows*cols x C x px x px], row-major cells."""
    b, c, h, w = x.shape
    px = h // rows
    return x.reshape(b, c, rows, px, cols, px).permute(0, 2, 4, 1, 3, 5).reshape(b, rows * cols, c, px, px)
