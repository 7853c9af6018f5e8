"""Keypoint networks (paper §III-B): raft boxes, grid vertices and seeds as heatmaps.

One small encoder-decoder serves all three (CenterNet-style heads): three stride-2
stages down to 1/8, then two upsampling steps with skip connections back to 1/2 of
the input, where the heads sit. Output channels: `heatmaps` logits (a sigmoid
gives the score), then 2 sub-pixel offsets of the keypoint from the pixel centre
(x, y), read at a heatmap's peak. The input is standardized per image and channel inside the network,
like the matching networks, so exposure and white balance drift do not matter.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as nnf

from .matching import Block

STRIDE = 2  # output pixel = STRIDE input pixels


def conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class KeypointNet(nn.Module):
    """image [B x H x W x 3] float BGR 0..255 (H, W multiples of 8) -> [B x heatmaps+2(+1) x H/2 x W/2]."""

    def __init__(self, widths: tuple[int, int, int], heatmaps: int, density: bool = False):
        super().__init__()
        a, b, c = widths
        self.heatmaps = heatmaps
        # The seed detector's last channel: seeds per output pixel, so that the sum
        # around a peak counts the seeds that landed on one another.
        self.density = density
        self.stem = conv_bn(3, a, 2)  # 1/2
        self.down1 = Block(a, b, 2)  # 1/4
        self.down2 = Block(b, c, 2)  # 1/8: context of a few cells
        self.lat1 = nn.Conv2d(c, b, 1)
        self.up1 = conv_bn(b, b)
        self.lat0 = nn.Conv2d(b, a, 1)
        self.up0 = conv_bn(a, a)
        self.head = nn.Conv2d(a, heatmaps + 2 + int(density), 1)
        with torch.no_grad():  # start heatmaps near the background prior (focal-loss practice)
            self.head.bias[:heatmaps] = -4.0
            if density:  # and the density at zero, so its loss does not swamp the heatmap's early on
                self.head.weight[-1].zero_()
                self.head.bias[-1] = 0.0

    def forward(self, x):
        x = x.permute(0, 3, 1, 2)
        mean = x.mean((2, 3), keepdim=True)
        std = x.std((2, 3), keepdim=True) + 1.0
        x = ((x - mean) / std).contiguous()  # NCHW: oneDNN's channels-last path crashed on these widths
        s2 = self.stem(x)
        s4 = self.down1(s2)
        s8 = self.down2(s4)
        u4 = self.up1(s4 + nnf.interpolate(self.lat1(s8), scale_factor=2.0, mode="nearest"))
        u2 = self.up0(s2 + nnf.interpolate(self.lat0(u4), scale_factor=2.0, mode="nearest"))
        return self.head(u2)


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss; target is a Gaussian heatmap with 1 at each keypoint."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target >= 0.99
    pos_loss = -((1 - p) ** alpha) * torch.log(p) * pos
    neg_loss = -((1 - target) ** beta) * (p**alpha) * torch.log(1 - p) * ~pos
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1)


def density_target(shape: tuple[int, int], pts: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """Seeds per output pixel: each keypoint (output pixels) spreads a Gaussian of sum 1."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    r = int(np.ceil(3 * sigma))
    for x, y in np.asarray(pts, np.float64).reshape(-1, 2):
        j, i = int(round(x)), int(round(y))
        ys, xs = np.mgrid[i - r : i + r + 1, j - r : j + r + 1]
        g = np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * sigma**2))
        g /= g.sum()
        keep = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
        np.add.at(out, (ys[keep], xs[keep]), g[keep].astype(np.float32))
    return out


def density_loss(pred: torch.Tensor, target: torch.Tensor, weight: float = 20.0) -> torch.Tensor:
    """Squared error between 3 x 3 sums (what a peak's count is read from), per output pixel.

    Squared, so that an ambiguous blob predicts its mean count (L1 gave the median,
    and fewer counted seeds). The weight puts it on the heatmap loss's scale: per
    seed instead (~400 pixels each) it was 60x the focal loss and the detector's
    recall fell to 29%."""
    box = lambda t: nnf.avg_pool2d(t[:, None], 3, 1, 1) * 9.0  # noqa: E731
    return weight * (box(pred) - box(target)).pow(2).mean()


class SeedCounter(nn.Module):
    """The seed counter: crops [N x 24 x 24 x 5] float (BGR 0..255, then the detector's seed
    probability and density, nqr_train.seeds.crops) -> logits [N x max_count + 1] of how
    many seeds the candidate peak at the crop's centre stands for.

    A second look at each peak, with a loss on exactly that question: the detector's
    density, trained per pixel, undercounts seeds piled in the hole."""

    def __init__(self, width: int = 16, max_count: int = 4):
        super().__init__()
        w = width
        self.width, self.max_count = width, max_count
        self.body = nn.Sequential(
            conv_bn(5, w),
            conv_bn(w, 2 * w, 2),
            conv_bn(2 * w, 2 * w),
            conv_bn(2 * w, 4 * w, 2),
            conv_bn(4 * w, 4 * w, 2),
        )  # 24 -> 3
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(4 * w * 9, 64), nn.ReLU(), nn.Linear(64, max_count + 1))

    def forward(self, x):
        x = x.permute(0, 3, 1, 2)
        image, maps = x[:, :3], x[:, 3:]
        mean = image.mean((2, 3), keepdim=True)
        std = image.std((2, 3), keepdim=True) + 1.0
        return self.head(self.body(torch.cat([(image - mean) / std, maps], 1).contiguous()))
