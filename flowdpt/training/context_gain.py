"""The model-alone context gain on training tasks, tracked while training: does the model read its context? The
full-context flow loss of fresh windows of each training task, with the window's own context and with that
of another training task of its group (the evaluation's "other task" rule), under the same flow noise (a paired
difference). Per domain, ``other - own`` > 0: the action depends on which task's transitions it reads; 0: it
acts from the query alone. Training tasks only. The training RNG is left as it was (``torch.random.fork_rng``),
so a run with the diagnostic trains draw for draw as one without."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from ..tasks.base import halfway_round

SEED = 0xC0DE  # the diagnostic's windows and flow noise: the same at every step, so steps compare


def other_task_index(tasks: list[Any], ti: int) -> int | None:
    """The index of the task half-way round ``tasks[ti]``'s group in name order (``halfway_round``), or None."""
    same = {t.name: i for i, t in enumerate(tasks) if t.group == tasks[ti].group}
    name = halfway_round(list(same), tasks[ti].name)
    return None if name is None else same[name]


@torch.no_grad()
def other_context_gain(model: torch.nn.Module, dataset: Any, collate: Callable, device: torch.device,
                       autocast: Callable, per_task: int = 4, chunk: int = 64) -> dict[str, float]:
    """{domain: mean full-context loss with another task's context minus with its own}, ``per_task`` windows each."""
    tasks = dataset.tasks
    own, other, domains = [], [], []
    for ti, t in enumerate(tasks):
        oi = other_task_index(tasks, ti)
        if oi is None:
            continue
        for j in range(per_task):
            a = dataset.window_sample(ti, np.random.default_rng([SEED, ti, j]))
            b = dataset.window_sample(oi, np.random.default_rng([SEED, oi, j]))
            own.append(a)
            other.append({**a, **{k: b[k] for k in ("context_observations", "context_actions", "context_rewards")}})
            domains.append(t.domain)
    if not own:
        return {}
    was_training = model.training
    model.eval()
    losses = []
    try:
        for items in (own, other):
            per_item = np.empty(len(items))
            with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                torch.manual_seed(SEED)  # the same flow noise for both passes: a paired difference
                for start in range(0, len(items), chunk):
                    part = items[start:start + chunk]
                    batch = [g.to(device) for g in collate(part)]
                    with autocast():
                        last = model.loss(batch)["per_position"][:, -1].float().cpu().numpy()
                    # collate orders rows by group: map them back to the items' order
                    rows = np.concatenate([np.flatnonzero([it["group"] == g.group for it in part]) for g in batch])
                    per_item[start + rows] = last
            losses.append(per_item)
    finally:
        model.train(was_training)
    gain = losses[1] - losses[0]
    return {d: float(np.mean(gain[[x == d for x in domains]])) for d in sorted(set(domains))}
