"""Task catalog: ``get_task``, ``select_tasks`` and the plugin API ``register_family``."""
from .base import Demonstrator, Episode, Task, policy_episodes
from .registry import all_tasks, families, get_task, load_plugins, register_family, select_tasks

__all__ = ["Task", "Demonstrator", "get_task", "select_tasks", "register_family", "all_tasks", "families",
           "load_plugins", "Episode", "policy_episodes"]
