"""Demonstrators: controllers that know the task (goal, true dynamics) and act well in it."""
from .analytic import GoalSeeker, LQRController, lqr_gain

__all__ = ["GoalSeeker", "LQRController", "lqr_gain"]
