"""Demonstrators that have to be trained: Stable-Baselines3 SAC/PPO (``train``, MuJoCo) and PPO in JAX over
vmapped Kinetix levels (``ppo_jax``), both exported as a ``flowdpt.tasks.actor.NumpyActor`` ``.npz``. A layer
above ``tasks`` (training needs their environments); tasks run the exported actors through ``NumpyActor``.
"""
