"""PPO in JAX over vmapped Kinetix environments (``flowdpt demonstrators train --env kinetix/<level>``).
PureJaxRL's recipe (one jitted ``lax.scan`` update over ``num_envs`` environments, GAE, clipped surrogate, tanh
MLPs, a state-independent log-std, running observation normalisation). It learns on Kinetix's shaped reward
(``train_dense_reward_scale``) but is evaluated, selected and shipped on the task's success-based return: every
``eval_every`` updates the deterministic actor plays the level once, and the best is exported as a
``NumpyActor`` ``.npz`` (runs without JAX) beside ``train_log.json`` and ``ppo_state.msgpack`` (``--resume``;
the environments restart at the level's start). Stops once solved at ``patience`` evaluations in a row."""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from itertools import takewhile
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import atomic_write, save_npz_atomic
from ..errors import FlowDPTError


@dataclass
class PPOConfig:
    """PureJaxRL's PPO, sized for a 2-core CPU (64 environments gain little over 512 there: DOMAINS.md)."""
    steps: int = 5_000_000
    num_envs: int = 64
    num_steps: int = 128
    epochs: int = 4
    minibatches: int = 8
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 128
    train_dense_reward_scale: float = 1.0
    eval_every: int = 5           # updates between evaluations of the deterministic actor
    patience: int = 3             # stop once it solves the level at this many evaluations in a row
    seed: int = 0

    @property
    def batch(self) -> int:
        return self.num_envs * self.num_steps


def export_actor(params: Any, obs_mean: np.ndarray, obs_var: np.ndarray, clip_obs: float) -> dict[str, np.ndarray]:
    """The Gaussian's mean as NumpyActor arrays: tanh layers, clipped to [-1, 1], with the normaliser's stats."""
    layers = [params["actor"][f"Dense_{i}"] for i in range(3)]
    arrays = {"n_layers": np.array(3), "activation": np.array("tanh"), "squash": np.array("clip"),
              "action_low": -np.ones(6, np.float32), "action_high": np.ones(6, np.float32),
              "obs_mean": np.asarray(obs_mean, np.float64), "obs_var": np.asarray(obs_var, np.float64),
              "clip_obs": np.array(float(clip_obs))}
    for i, layer in enumerate(layers):
        arrays[f"w{i}"] = np.asarray(layer["kernel"], np.float32).T  # flax kernels are (in, out)
        arrays[f"b{i}"] = np.asarray(layer["bias"], np.float32)
    return arrays


def train_kinetix_demonstrator(task_name: str, out: str | Path, *, cfg: PPOConfig | None = None,
                               resume: bool = False, progress: bool = True) -> Path:
    """Train a PPO actor on one Kinetix level and return the path of the best exported ``.npz``."""
    from ..tasks import get_task
    from ..tasks.domains import kinetix as kx
    jax = kx.import_kinetix("training a Kinetix demonstrator")
    import jax.numpy as jnp
    import flax.linen as nn
    import optax
    from flax import serialization
    from flax.training.train_state import TrainState
    from tqdm.auto import tqdm

    task = get_task(task_name)
    if task.domain != kx.DOMAIN:
        raise FlowDPTError(f"{task_name!r} is not a Kinetix task (kinetix/<level>)")
    cfg = cfg or PPOConfig()
    if cfg.batch % cfg.minibatches:
        raise FlowDPTError(f"num_envs * num_steps ({cfg.batch}) must divide into {cfg.minibatches} minibatches")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    best_path, log_path, state_path = out / f"{task.short_name}.npz", out / "train_log.json", out / "ppo_state.msgpack"
    level, size = kx.level_state(task.params["level"]), task.params["size"]
    env, params = kx.make_engine(size, cfg.train_dense_reward_scale, auto_reset=True)
    eval_env, eval_params = kx.make_engine(size, 0.0, auto_reset=False)
    obs_dim, act_dim, clip_obs = kx.OBS_DIMS[size], kx.ACTION_DIM, 10.0
    updates_total = max(1, cfg.steps // cfg.batch)

    ortho = nn.initializers.orthogonal

    def mlp(x, out: int, out_scale: float):
        """Two tanh layers and a linear output (PureJaxRL's init): the calling compact module's Dense_0..2."""
        for _ in range(2):
            x = nn.tanh(nn.Dense(cfg.hidden, kernel_init=ortho(np.sqrt(2)))(x))
        return nn.Dense(out, kernel_init=ortho(out_scale))(x)

    class Actor(nn.Module):
        @nn.compact
        def __call__(self, x):
            return mlp(x, act_dim, 0.01), self.param("log_std", nn.initializers.zeros, (act_dim,))

    class Critic(nn.Module):
        @nn.compact
        def __call__(self, x):
            return mlp(x, 1, 1.0)[..., 0]

    actor, critic = Actor(), Critic()

    def apply(p, obs):
        mean, log_std = actor.apply({"params": p["actor"]}, obs)
        return mean, log_std, critic.apply({"params": p["critic"]}, obs)

    def log_prob(mean, log_std, a):
        return jnp.sum(-0.5 * ((a - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)

    def normalise(stats, obs):
        mean, var, _ = stats
        return jnp.clip((obs - mean) / jnp.sqrt(var + 1e-8), -clip_obs, clip_obs)

    def update_stats(stats, batch):  # parallel Welford, as SB3's RunningMeanStd
        mean, var, count = stats
        b_mean, b_var, b_count = batch.mean(0), batch.var(0), batch.shape[0]
        delta, total = b_mean - mean, count + b_count
        m2 = var * count + b_var * b_count + delta ** 2 * count * b_count / total
        return mean + delta * b_count / total, m2 / total, total

    key, ka, kc = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
    dummy = jnp.zeros((obs_dim,))
    init = {"actor": actor.init(ka, dummy)["params"], "critic": critic.init(kc, dummy)["params"]}
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr, eps=1e-5))
    state = TrainState.create(apply_fn=None, params=init, tx=tx)
    stats = (jnp.zeros(obs_dim), jnp.ones(obs_dim), jnp.array(1e-4))
    log: dict[str, Any] = {"task": task.name, "level": task.params["level"], "config": asdict(cfg), "evals": [],
                           "updates": 0, "env_steps": 0, "minutes": 0.0}
    if resume and state_path.exists() and log_path.exists():
        restored = serialization.from_bytes({"train": state, "stats": stats, "key": key}, state_path.read_bytes())
        state, stats, key = restored["train"], tuple(restored["stats"]), restored["key"]
        log = json.loads(log_path.read_text())
        log["config"] = asdict(cfg)  # a resumed run may have a larger budget
        log.pop("stopped", None)
    best = max(((e["return"], e["stochastic_success"]) for e in log["evals"]), default=(-np.inf, -np.inf))
    streak = len(list(takewhile(lambda e: e["return"] > 0, reversed(log["evals"]))))  # the last evals that solved it

    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None, None))

    @jax.jit
    def update(state, stats, env_obs, env_states, ep_ret, key, level):  # level is an argument: one compile per size
        def one_step(carry, _):
            env_obs, env_states, ep_ret, key = carry
            key, ks, ke = jax.random.split(key, 3)
            mean, log_std, value = apply(state.params, normalise(stats, env_obs))
            action = mean + jnp.exp(log_std) * jax.random.normal(ks, mean.shape)
            logp = log_prob(mean, log_std, action)
            keys = jax.random.split(ke, cfg.num_envs)
            obs2, states2, reward, done, info = v_step(keys, env_states, jnp.clip(action, -1, 1), params, level)
            ep_ret = ep_ret + reward
            finished = (done, info["GoalR"] & done, ep_ret)
            ep_ret = jnp.where(done, 0.0, ep_ret)
            tr = (env_obs, action, logp, value, reward, done.astype(jnp.float32))
            return (obs2, states2, ep_ret, key), (tr, finished)

        (env_obs, env_states, ep_ret, key), (traj, finished) = jax.lax.scan(
            one_step, (env_obs, env_states, ep_ret, key), None, cfg.num_steps)
        obs_b, act_b, logp_b, val_b, rew_b, done_b = traj
        _, _, last_val = apply(state.params, normalise(stats, env_obs))

        def gae(carry, t):
            adv, next_val = carry
            reward, done, value = t
            delta = reward + cfg.gamma * next_val * (1 - done) - value
            adv = delta + cfg.gamma * cfg.gae_lambda * (1 - done) * adv
            return (adv, value), adv

        _, adv = jax.lax.scan(gae, (jnp.zeros_like(last_val), last_val), (rew_b, done_b, val_b), reverse=True)
        targets = adv + val_b
        x_b = normalise(stats, obs_b)
        flat = jax.tree.map(lambda a: a.reshape((cfg.batch,) + a.shape[2:]), (x_b, act_b, logp_b, val_b, adv, targets))

        def loss_fn(p, mb):
            x, a, old_logp, old_v, advantage, target = mb
            mean, log_std, value = apply(p, x)
            ratio = jnp.exp(log_prob(mean, log_std, a) - old_logp)
            advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
            pg = -jnp.minimum(ratio * advantage, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * advantage).mean()
            v_clip = old_v + jnp.clip(value - old_v, -cfg.clip_eps, cfg.clip_eps)
            v_loss = 0.5 * jnp.maximum((value - target) ** 2, (v_clip - target) ** 2).mean()
            entropy = jnp.sum(log_std + 0.5 * np.log(2 * np.pi * np.e))
            return pg + cfg.vf_coef * v_loss - cfg.ent_coef * entropy, (pg, v_loss, entropy)

        def epoch(carry, _):
            state, key = carry
            key, kp = jax.random.split(key)
            perm = jax.random.permutation(kp, cfg.batch)
            mbs = jax.tree.map(lambda a: a[perm].reshape((cfg.minibatches, -1) + a.shape[1:]), flat)

            def minibatch(state, mb):
                grads, aux = jax.grad(loss_fn, has_aux=True)(state.params, mb)
                return state.apply_gradients(grads=grads), aux

            state, aux = jax.lax.scan(minibatch, state, mbs)
            return (state, key), aux

        (state, key), aux = jax.lax.scan(epoch, (state, key), None, cfg.epochs)
        stats = update_stats(stats, obs_b.reshape(cfg.batch, obs_dim))
        done_f, goal_f, ret_f = finished
        metrics = {"episodes": done_f.sum(), "successes": goal_f.sum(),
                   "shaped_return": jnp.where(done_f, ret_f, 0.0).sum() / jnp.maximum(done_f.sum(), 1),
                   "entropy": aux[2].mean()}
        return state, stats, env_obs, env_states, ep_ret, key, metrics

    @jax.jit
    def evaluate(p, stats, level):
        """One deterministic episode on the task's return (the level starts the same every time)."""
        def body(carry, _):
            obs, st, ret, alive = carry
            mean, _, _ = apply(p, normalise(stats, obs))
            obs, st, reward, done, _ = eval_env.step(jax.random.PRNGKey(0), st, jnp.clip(mean, -1, 1), eval_params)
            ret = ret + jnp.where(alive, reward, 0.0)
            return (obs, st, ret, alive & ~done), None

        (_, _, ret, _), _ = jax.lax.scan(body, (eval_env.get_obs(level), level, 0.0, True), None, kx.EPISODE_LENGTH)
        return ret

    env_states = jax.tree.map(lambda x: jnp.broadcast_to(x, (cfg.num_envs,) + x.shape), level)
    env_obs = jax.vmap(env.get_obs)(env_states)
    ep_ret = jnp.zeros(cfg.num_envs)
    t0 = time.perf_counter() - 60 * log["minutes"]
    episodes = successes = 0  # of the training episodes since the last evaluation
    bar = tqdm(total=updates_total, initial=min(log["updates"], updates_total), desc=task.short_name,
               unit="update", disable=not progress)
    while log["updates"] < updates_total and streak < cfg.patience:
        state, stats, env_obs, env_states, ep_ret, key, m = update(state, stats, env_obs, env_states, ep_ret, key,
                                                                   level)
        log["updates"] += 1
        log["env_steps"] = log["updates"] * cfg.batch
        episodes, successes = episodes + int(m["episodes"]), successes + int(m["successes"])
        bar.update()
        if log["updates"] % cfg.eval_every and log["updates"] != updates_total:
            continue
        ret = float(evaluate(state.params, stats, level))
        success = successes / max(episodes, 1)
        episodes = successes = 0
        log["minutes"] = (time.perf_counter() - t0) / 60
        log["evals"].append({"updates": log["updates"], "env_steps": log["env_steps"], "return": ret,
                             "stochastic_success": success, "shaped_return": float(m["shaped_return"]),
                             "entropy": float(m["entropy"]), "minutes": log["minutes"]})
        streak = streak + 1 if ret > 0 else 0
        if (ret, success) > best:
            best = (ret, success)
            mean, var, _ = (np.asarray(s) for s in stats)
            arrays = export_actor(jax.device_get(state.params), mean, var, clip_obs)
            arrays.update(env_id=np.array(task.name), algo=np.array("ppo-jax"), seed=np.array(cfg.seed),
                          trained_steps=np.array(log["env_steps"]), eval_return=np.array(ret))
            save_npz_atomic(best_path, arrays)
            log["best"] = {"env_steps": log["env_steps"], "return": ret, "stochastic_success": success}
        atomic_write(state_path, serialization.to_bytes({"train": state, "stats": stats, "key": key}))
        atomic_write(log_path, json.dumps(log, indent=1))
        bar.set_postfix(ret=f"{ret:+.2f}", succ=f"{success:.2f}", best=f"{best[0]:+.2f}")
    bar.close()
    log["stopped"] = "solved" if streak >= cfg.patience else "budget"
    atomic_write(log_path, json.dumps(log, indent=1))
    if not best_path.exists():
        raise FlowDPTError(f"{task.name}: no evaluation ran (steps {cfg.steps} < one update of {cfg.batch})")
    return best_path
