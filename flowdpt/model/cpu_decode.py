"""The flow head's Heun decode compiled for the CPU with numba, hand-written because a library is slower here: a
decode is 2 x M (M = 32) evaluations of four small matmuls in sequence, and at a few rows torch's per-op dispatch
(~3.5 us an addmm) or NumPy's (~1.5 us) costs more than the arithmetic: a tiny-preset decode took 1.0 ms in torch,
0.9 ms in NumPy, 0.17 ms here (one thread). The loop is ``FlowHead.sample``'s torch path (which tests compare it
with); numba is imported on the first decode, never with flowdpt, and without it the torch path runs."""
from __future__ import annotations

from typing import Callable

import numpy as np

# Rows up to which the kernel beats torch (tiny preset, one thread: 0.33 vs 1.34 ms at 1 row, 1.73 vs 2.18 at
# 16, 3.15 vs 2.97 at 32): past it the unfused elementwise ops cost more than torch's dispatch saves.
MAX_ROWS = 16

_kernel: Callable | None = None
_tried = False


def kernel() -> Callable | None:
    """The compiled Heun loop (once per process; its disk cache loads in under a second), or None without numba."""
    global _kernel, _tried
    if _tried:
        return _kernel
    _tried = True
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency; a platform without its wheels falls back
        return None

    @numba.njit(cache=True)
    def heun_flow(x, fixed, w_x, b_x, w_xt, w_mid, b_mid, w_last, b_last, slope, steps):  # pragma: no cover
        # (numba compiles this body; coverage cannot see it) -- v(x, k) = last(lrelu(mid(lrelu(
        # x-part of first(lrelu(noise_emb(x))) + fixed[k])))), Heun with 2 evaluations a step
        dt = np.float32(1.0 / steps)
        half = np.float32(0.5 / steps)
        for k in range(steps):
            u = x @ w_x + b_x
            u = np.maximum(u, slope * u) @ w_xt + fixed[k]
            u = np.maximum(u, slope * u) @ w_mid + b_mid
            k1 = np.maximum(u, slope * u) @ w_last + b_last
            y = x + dt * k1
            u = y @ w_x + b_x
            u = np.maximum(u, slope * u) @ w_xt + fixed[k + 1]
            u = np.maximum(u, slope * u) @ w_mid + b_mid
            k2 = np.maximum(u, slope * u) @ w_last + b_last
            x = x + half * (k1 + k2)
        return x

    _kernel = heun_flow
    return _kernel


def contiguous(a: np.ndarray) -> np.ndarray:
    """``a`` itself where it is contiguous in C or Fortran order (a weight's transpose is a Fortran-ordered
    view), else a C-ordered copy (the first layer's x-slice): numba's matmul is slow on strided arrays."""
    return a if a.flags.c_contiguous or a.flags.f_contiguous else np.ascontiguousarray(a)


def heun_flow(x0: np.ndarray, fixed: np.ndarray, weights: list[np.ndarray], slope: float, steps: int) -> np.ndarray:
    """Actions (N, a) from noise x0: ``fixed`` (steps + 1, N, d), the first layer's part from h and t; ``weights``
    (noise_emb W^T, b, first's x-slice W^T, mid W^T, b, last W^T, b), float32, each ``contiguous``."""
    k = kernel()
    if k is None:
        raise RuntimeError("numba is not installed: the CPU decode kernel is unavailable")
    return k(np.ascontiguousarray(x0, np.float32), np.ascontiguousarray(fixed, np.float32), *weights,
             np.float32(slope), int(steps))
