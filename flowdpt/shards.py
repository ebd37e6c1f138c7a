"""``--shard K/N``: the K-th of N disjoint, deterministic slices of a task list, for SLURM arrays and nodes."""
from __future__ import annotations

from typing import Sequence, TypeVar

from .errors import FlowDPTError

T = TypeVar("T")


def parse_shard(spec: str | None) -> tuple[int, int] | None:
    """``"2/4"`` -> (2, 4); None or "" -> None. K counts from 1, like SLURM_ARRAY_TASK_ID with --array=1-N."""
    if not spec:
        return None
    try:
        k, n = (int(x) for x in str(spec).split("/"))
    except ValueError:
        raise FlowDPTError(f"--shard must look like K/N with whole numbers (e.g. 1/4), got {spec!r}") from None
    if n < 1 or not 1 <= k <= n:
        raise FlowDPTError(f"--shard {spec!r}: need 1 <= K <= N, got K={k}, N={n}")
    return k, n


def take_shard(items: Sequence[T], spec: str | tuple[int, int] | None, key=str) -> list[T]:
    """Items sorted by ``key``, every N-th one from position K-1: the N shards are disjoint and cover all,
    and neighbouring (similar, similarly slow) tasks land on different shards."""
    kn = parse_shard(spec) if isinstance(spec, (str, type(None))) else spec
    ordered = sorted(items, key=key)
    return ordered if kn is None else ordered[kn[0] - 1::kn[1]]
