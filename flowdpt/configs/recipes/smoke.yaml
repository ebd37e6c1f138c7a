# The whole pipeline on the two built-in families in a few minutes; CI runs it (and kills it to test resuming).
name: smoke
description: collect -> train -> evaluate -> report on point-goal and linear-lqr, tiny model, minutes
suites:
  point-goal: {tasks: "point-goal/angle-0[0-4]*", train_episodes: 30, test_episodes: 2,
               score_episodes: 3, eval_seeds: 2, online_episodes: 2, eval_train_tasks: 2,
               collect_steps_per_s: 4000, eval_steps_per_s: 300}
  linear-lqr: {tasks: "linear-lqr/sys-03[0-3]", train_episodes: 30, test_episodes: 2,
               score_episodes: 3, eval_seeds: 2, online_episodes: 2, eval_train_tasks: 2,
               collect_steps_per_s: 4000, eval_steps_per_s: 300}
collect: {workers: 1}
train:
  model: {n_layers: 2, n_heads: 2, d_model: 64, d_ff: 128, obs_emb: 31, act_emb: 31, rew_emb: 2, context_len: 16}
  data: {weights: domain, obs_norm: group}
  optim: {lr: 1.0e-3, warmup_ratio: 0.05}
  batch_size: 8
  steps: 30
  save_every: 10
  log_every: 10
  threads: 1
eval: {workers: 2, prompt_source: dataset}
expect: {train_step_s: 0.02}
