"""The torch module of the PointNet-style baseline (``handbench.estimators.baselines``).

Importing this module imports torch; ``baselines.py`` imports it only when a network is built.
"""

from __future__ import annotations

from torch import nn

from handbench.estimators.layers import PointBatchNorm


class PointNetNet(nn.Module):
    """points (B, N, 3) -> {"vector": (B, J), "joints": (B, J/3, 3)}."""

    def __init__(self, point_mlp, head, out_dim):
        super().__init__()
        layers, k = [], 3
        for w in point_mlp:
            layers += [nn.Linear(k, w), PointBatchNorm(w), nn.ReLU()]
            k = w
        self.point_mlp = nn.Sequential(*layers)
        layers = []
        for w in head:
            # No batch norm after pooling: a rank may see a single frame in a step.
            layers += [nn.Linear(k, w), nn.ReLU()]
            k = w
        layers.append(nn.Linear(k, out_dim))
        self.head = nn.Sequential(*layers)

    def forward(self, points):
        feats = self.point_mlp(points).amax(dim=1)  # (B, K): order-invariant
        vector = self.head(feats)
        return {"vector": vector, "joints": vector.reshape(vector.shape[0], -1, 3)}
