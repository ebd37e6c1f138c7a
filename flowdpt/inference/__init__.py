"""Inference: the Agent."""
from .agent import Agent

__all__ = ["Agent"]
