"""Demonstrators that have to be trained: Stable-Baselines3 SAC/PPO (``train``, MuJoCo) and PPO in JAX over
vmapped Kinetix levels (``ppo_jax``), both exported as a ``flowdpt.tasks.actor.NumpyActor`` ``.npz``.

A layer above ``tasks``: training needs the task's environment. The demonstrators that need no training (the
built-in families' analytic controllers, Meta-World's scripted policies, CityLearn's LP) live beside their
tasks, and the tasks run the trained ones through ``NumpyActor``, so ``tasks`` never imports this package.
"""
