"""Demonstrators: controllers that know the task (goal, true dynamics) and act well in it."""
from .analytic import DetourSeeker, GoalSeeker, LQRController, lqr_gain, segment_hits_disk

__all__ = ["DetourSeeker", "GoalSeeker", "LQRController", "lqr_gain", "segment_hits_disk"]
