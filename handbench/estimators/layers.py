"""Torch layers shared by handbench's networks (importing this module imports torch)."""

from __future__ import annotations

from torch import nn


class PointBatchNorm(nn.BatchNorm1d):
    """Batch norm over the channels of (B, N, K) point features (statistics over B x N)."""

    def forward(self, x):
        return super().forward(x.reshape(-1, x.shape[-1])).reshape(x.shape)
