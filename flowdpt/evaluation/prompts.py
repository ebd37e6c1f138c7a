"""What an offline job's prompt is built from, and the anchors that normalise a job's score."""
from __future__ import annotations

from typing import Any

from ..errors import FlowDPTError
from ..tasks import get_task

PROMPT_SOURCES = ("dataset", "demonstrator")


def anchors(meta: dict[str, Any], task: str) -> tuple[float, float]:
    """(random, demonstrator) score of ``task`` from its checkpoint metadata: what normalises its returns."""
    r, d = meta.get("random_score"), meta.get("demonstrator_score", meta.get("expert_score"))
    if r is None or d is None:
        raise FlowDPTError(f"task {task!r} has no random_score/demonstrator_score in the checkpoint metadata; "
                           f"collect it with flowdpt collect, which measures both")
    return float(r), float(d)


def make_prompt(source: str, task_name: str, size: int, data: str | None, seed: int):
    """A prompt of ``size`` transitions of ``task_name``: the end of its history in the dataset ``data``, or
    its demonstrator's rollouts."""
    from ..data.prompts import prompt_from_dataset, prompt_from_demonstrator
    if source == "dataset":
        if not data:
            raise FlowDPTError("--prompt-source dataset needs --data DIR (the dataset holding the task's history); "
                               "or use --prompt-source demonstrator")
        return prompt_from_dataset(data, task_name, size)
    if source == "demonstrator":
        return prompt_from_demonstrator(get_task(task_name), size, seed=10_000 + seed)
    raise FlowDPTError(f"unknown prompt source {source!r}; expected {' or '.join(map(repr, PROMPT_SOURCES))}")
