"""Plant-pixel network: which pixels of a normalized grow raft are plant.

A colour-and-texture classifier small enough for a grower: a 3 x 3 stride-2 layer, a
3 x 3 layer at half resolution and a 1 x 1 head (~0.2 GFLOP for a raft at 40 px per
cell). It is trained on plant
cover per sub-patch (what a farm's truth, or its labellers, give), so its per-pixel
probabilities averaged over a sub-patch estimate that cover. Unlike excess green it
learns every crop's colour, red and purple leaves included (docs/results.md).
"""

from __future__ import annotations

from torch import nn

STRIDE = 2


class PlantNet(nn.Module):
    """raft [B x H x W x 3] float BGR 0..255 -> plant logits [B x 1 x H/2 x W/2]."""

    def __init__(self, width: int = 16, context: bool = True):
        super().__init__()
        self.width = width
        self.stem = nn.Sequential(nn.Conv2d(3, width, 3, STRIDE, 1), nn.ReLU())
        # context: a 3 x 3 second layer (a leaf's edge from its neighbours), else 1 x 1.
        k = 3 if context else 1
        self.mix = nn.Sequential(nn.Conv2d(width, width, k, 1, k // 2), nn.ReLU())
        self.head = nn.Conv2d(width, 1, 1)

    def forward(self, x):
        # A fixed scale, not per-image standardization: a raft's mean colour moves as
        # its plants grow, and the colour is what tells plant from soil.
        x = (x.permute(0, 3, 1, 2) / 255.0 - 0.5).contiguous()
        return self.head(self.mix(self.stem(x)))
