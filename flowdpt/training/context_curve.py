"""The context-use diagnostic of training: per group, the flow loss at position k, which sees k context transitions
(a flat curve: the group acts from the query alone). The loss is noisy per position, so positions are pooled in
power-of-two buckets (0, 1, 2-3, 4-7, ...) over the logging interval; a NaN position is one the model did not
train at (the cached layout trains a sample of prefixes)."""
from __future__ import annotations

import numpy as np
import torch


def buckets(n_positions: int) -> list[tuple[int, int]]:
    """[lo, hi) position ranges: 0, 1, 2-3, 4-7, ... up to n_positions."""
    out, lo = [(0, 1)], 1
    while lo < n_positions:
        hi = min(2 * lo, n_positions)
        out.append((lo, hi))
        lo = hi
    return out


class ContextCurve:
    """Accumulates per-group sums of the per-position loss between two log rows."""

    def __init__(self):
        self.sums: dict[str, np.ndarray] = {}
        self.rows: dict[str, np.ndarray] = {}  # per position: rows that had a loss there

    def add(self, groups: list[str], counts: list[int], per_position: torch.Tensor) -> None:
        for g, block in zip(groups, np.split(per_position.float().cpu().numpy(), np.cumsum(counts)[:-1])):
            self.sums[g] = self.sums.get(g, 0.0) + np.nansum(block, 0)
            self.rows[g] = self.rows.get(g, 0) + (~np.isnan(block)).sum(0)

    def flush(self) -> dict[str, dict[str, float]]:
        """{group: {"0": loss, "1": ..., "2-3": ..., ...}} for the interval, then start over."""
        out = {}
        for g, s in sorted(self.sums.items()):
            n = self.rows[g]
            out[g] = {}
            for lo, hi in buckets(len(s)):
                if n[lo:hi].sum():  # the bucket's mean loss over the positions trained at
                    out[g][f"{lo}" if hi - lo == 1 else f"{lo}-{hi - 1}"] = float(s[lo:hi].sum() / n[lo:hi].sum())
        self.sums, self.rows = {}, {}
        return out


def context_gain(curve: dict[str, float]) -> float:
    """Query-only loss minus the loss of the largest context bucket: > 0 when the context helps."""
    vals = list(curve.values())
    return float(vals[0] - vals[-1])
