"""The conditions an evaluation job runs in: online, its own prompt, another task's prompt, an empty context,
and its own prompt with REGENT's action mix. Every caller builds its jobs with ``condition_jobs``, so "another
task" means one thing everywhere (``tasks.base.halfway_round``, which training's context gain uses too)."""
from __future__ import annotations

from typing import Sequence

from ..errors import FlowDPTError
from ..tasks import Task, get_task
from ..tasks.base import halfway_round
from .jobs import EvalJob
from .prompts import PROMPT_SOURCES

CONDITIONS = ("online", "own", "other", "empty", "mix")


def other_task(task: Task, pool: Sequence[Task]) -> Task | None:
    """Another task of the same group (and shapes) in ``pool`` for the wrong-prompt control: the one half-way
    round the group's sorted list (``halfway_round``). None when the pool holds no other task of the group."""
    same = {t.name: t for t in pool if t.group == task.group and t.obs_dim == task.obs_dim
            and t.action_dim == task.action_dim}
    name = halfway_round(list(same), task.name)
    return None if name is None else same[name]


def condition_jobs(tasks: Sequence[str | Task], conditions: Sequence[str], *, prompt_size: int,
                   episodes: int, seeds: int, online_episodes: int | None = None, online_seeds: int | None = None,
                   prompt_source: str = "demonstrator", pool: Sequence[str | Task] | None = None,
                   retrieval_lambda: float | None = None, mix_lambda: float | None = None) -> list[EvalJob]:
    """The jobs of ``tasks`` under each of ``conditions``; online ones run ``online_episodes`` x ``online_seeds``
    (default: the offline ``episodes`` x ``seeds``). ``other``: ``other_task`` in ``pool`` (default: ``tasks``),
    none for a task without one. The online, own and other jobs carry ``retrieval_lambda`` (None: the run's; 0: the
    model alone); ``mix`` is the own prompt with the mix ``mix_lambda`` (> 0), so both are measured."""
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad:
        raise FlowDPTError(f"unknown evaluation condition {bad[0]!r}; expected one of {', '.join(CONDITIONS)}")
    if "mix" in conditions and not (mix_lambda and mix_lambda > 0):
        raise FlowDPTError(f"evaluation condition 'mix' needs mix_lambda > 0 (the action mix's weight), "
                           f"got {mix_lambda!r}")
    if prompt_source not in PROMPT_SOURCES:
        raise FlowDPTError(f"unknown prompt source {prompt_source!r}; expected "
                           f"{' or '.join(map(repr, PROMPT_SOURCES))}")
    ts = [get_task(t) if isinstance(t, str) else t for t in tasks]
    pool_ts = ts if pool is None else [get_task(t) if isinstance(t, str) else t for t in pool]
    on_ep = episodes if online_episodes is None else online_episodes
    on_s = seeds if online_seeds is None else online_seeds
    jobs: list[EvalJob] = []
    for t in ts:
        for c in conditions:
            if c == "online":
                jobs.append(EvalJob(t.name, "online", on_ep, on_s, label="online", retrieval_lambda=retrieval_lambda))
            elif c in ("own", "mix"):
                jobs.append(EvalJob(t.name, "offline", episodes, seeds, prompt_size, prompt_source, label=c,
                                    retrieval_lambda=float(mix_lambda) if c == "mix" else retrieval_lambda))
            elif c == "other":
                o = other_task(t, pool_ts)
                if o is not None:
                    jobs.append(EvalJob(t.name, "offline", episodes, seeds, prompt_size, prompt_source, o.name,
                                        label="other", retrieval_lambda=retrieval_lambda))
            else:
                jobs.append(EvalJob(t.name, "offline", episodes, seeds, 0, label="empty"))
    return jobs
