"""Noise schedules for Continuous Noise Distillation: eps for episode n of N, from 1 (random) to 0 (demonstrator).
The paper gives no formula: ``power`` is (1 - n/(N-1))^p, ``linear`` p = 1, ``exponential`` exp(-k n/(N-1))
rescaled to end at 0; others can be registered."""
from __future__ import annotations

import math
from typing import Callable

from ..errors import FlowDPTError

Schedule = Callable[[int, int], float]
SCHEDULES: dict[str, Callable[..., Schedule]] = {}


def register_schedule(name: str):
    def deco(fn):
        SCHEDULES[name] = fn
        return fn
    return deco


def _frac(n: int, total: int) -> float:
    return n / (total - 1) if total > 1 else 1.0


@register_schedule("power")
def power(p: float = 2.0) -> Schedule:
    return lambda n, total: (1.0 - _frac(n, total)) ** p


@register_schedule("linear")
def linear() -> Schedule:
    return power(1.0)


@register_schedule("exponential")
def exponential(k: float = 5.0) -> Schedule:
    return lambda n, total: (math.exp(-k * _frac(n, total)) - math.exp(-k)) / (1.0 - math.exp(-k))


def make_schedule(name: str, **kwargs) -> Schedule:
    if name not in SCHEDULES:
        raise FlowDPTError(f"unknown noise schedule {name!r}; expected one of {', '.join(sorted(SCHEDULES))}")
    return SCHEDULES[name](**kwargs)
