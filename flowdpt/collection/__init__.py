"""Continuous Noise Distillation data collection."""
from .collect import CollectConfig, collect, collect_history, collect_task, is_complete, score_rollouts, task_dir
from .schedules import SCHEDULES, make_schedule, register_schedule

__all__ = ["CollectConfig", "collect", "collect_history", "collect_task", "is_complete", "score_rollouts", "task_dir",
           "SCHEDULES", "make_schedule", "register_schedule"]
