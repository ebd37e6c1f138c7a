"""Evaluation scoring (normalised scores, IQM with stratified-bootstrap CIs) and plots. The plot functions load
on first use, so `import flowdpt.evaluation` does not import matplotlib."""
from .scores import (Aggregate, IQMResult, ScoreError, TaskSummary, aggregate, group_records, iqm,
                     iqm_ci, iqm_episode_range, normalize)

__all__ = ["Aggregate", "IQMResult", "ScoreError", "TaskSummary", "aggregate", "group_records", "iqm", "iqm_ci",
           "iqm_episode_range", "normalize", "plot_online", "plot_offline"]


def __getattr__(name):
    if name in ("plot_online", "plot_offline"):
        from . import plots
        return getattr(plots, name)
    raise AttributeError(f"module 'flowdpt.evaluation' has no attribute {name!r}")
