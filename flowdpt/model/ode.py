"""Heun's method (explicit trapezoid) on a uniform grid: the paper's action decoder."""
from __future__ import annotations

from typing import Callable

import torch

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # v(x, t) with t of shape (N, 1)


def heun(field: Field, x0: torch.Tensor, steps: int = 32, t0: float = 0.0, t1: float = 1.0) -> torch.Tensor:
    """Integrate dx/dt = field(x, t) from t0 to t1 with ``steps`` uniform Heun steps (2 evaluations each)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    x = x0
    dt = (t1 - t0) / steps
    full = lambda v: torch.full((x.shape[0], 1), v, device=x.device, dtype=x.dtype)  # noqa: E731
    for k in range(steps):
        k1 = field(x, full(t0 + k * dt))
        k2 = field(x + dt * k1, full(t0 + (k + 1) * dt))
        x = x + 0.5 * dt * (k1 + k2)
    return x
