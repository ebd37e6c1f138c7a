"""Heun's method (explicit trapezoid) on a uniform grid: the paper's action decoder."""
from __future__ import annotations

from typing import Callable

import torch

from ..errors import ConfigError

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # v(x, t) with t of shape (N, 1)


def grid(steps: int, t0: float = 0.0, t1: float = 1.0) -> list[float]:
    """The ``steps + 1`` times Heun evaluates at, t0 + k dt, exactly as ``heun`` computes them."""
    dt = (t1 - t0) / steps
    return [t0 + k * dt for k in range(steps + 1)]


def heun(field: Field, x0: torch.Tensor, steps: int = 32, t0: float = 0.0, t1: float = 1.0,
         grid_index: bool = False) -> torch.Tensor:
    """Integrate dx/dt = field(x, t) in ``steps`` Heun steps; ``grid_index``: field(x, k) for t-precomputing fields."""
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    x = x0
    dt = (t1 - t0) / steps
    times = grid(steps, t0, t1)
    full = lambda v: torch.full((x.shape[0], 1), v, device=x.device, dtype=x.dtype)  # noqa: E731
    at = (lambda k: k) if grid_index else (lambda k: full(times[k]))  # noqa: E731
    for k in range(steps):
        k1 = field(x, at(k))
        k2 = field(torch.add(x, k1, alpha=dt), at(k + 1))  # x + dt k1, one op
        x = torch.add(x, torch.add(k1, k2), alpha=0.5 * dt)
    return x
