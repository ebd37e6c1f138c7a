# The `cpu` recipe with Kinetix as an eighth suite (a trained demonstrator per level) and near-demonstrator
# training contexts (late_windows): issue 18's levers of the fifth run. Steps were cut to 4,500 to fit a
# session whose machine ran about 2x slower than the fourth run's (docs/REPRODUCE.md, fifth run, has the measured
# times); the fourth run (seven suites, 12,000 steps) took 112 min on its machine.
name: cpu-kinetix
description: eight suites (cpu + Kinetix), tiny model, near-demonstrator windows; about 3 h on the fifth run's 2 CPU cores
suites:
  industrial_benchmark: {train_episodes: 30, test_episodes: 4, score_episodes: 5, eval_seeds: 3,
                         online_episodes: 3, eval_train_tasks: 8, collect_steps_per_s: 10000, eval_steps_per_s: 80}
  controlgym: {train_episodes: 40, test_episodes: 4, score_episodes: 5, eval_seeds: 3, online_episodes: 2,
               collect_steps_per_s: 12000, eval_steps_per_s: 80}
  mujoco: {train_episodes: 24, test_episodes: 3, score_episodes: 5, eval_seeds: 3, online_episodes: 2,
           eval_train_tasks: 8, eval_test_tasks: 9, collect_steps_per_s: 10000, eval_steps_per_s: 80}
  metaworld: {tasks: "metaworld/*,metaworld-ml1/*", train_episodes: 50, test_episodes: 3, score_episodes: 5,
              eval_seeds: 3, online_episodes: 3, eval_train_tasks: 15, eval_test_tasks: 15,
              collect_steps_per_s: 2000, eval_steps_per_s: 80}
  citylearn: {train_episodes: 8, test_episodes: 2, score_episodes: 2, eval_seeds: 2, online_episodes: 2,
              eval_train_tasks: 6, collect_steps_per_s: 300, eval_steps_per_s: 70}
  metadrive: {train_episodes: 8, test_episodes: 2, score_episodes: 2, eval_seeds: 2, online_episodes: 2,
              eval_train_tasks: 6, collect_steps_per_s: 800, eval_steps_per_s: 60}
  sinergym: {train_episodes: 3, test_episodes: 1, score_episodes: 1, eval_seeds: 2, online_episodes: 2,
             eval_train_tasks: 4, eval_test_tasks: 4, online_test: false, collect_steps_per_s: 1300,
             eval_steps_per_s: 70}
  kinetix: {train_episodes: 50, test_episodes: 10, score_episodes: 5, eval_seeds: 2, online_episodes: 2,
            eval_train_tasks: 6, collect_steps_per_s: 400, eval_steps_per_s: 60}
collect: {workers: 2}
train:
  # The cached-context layout with a query state per query copy: 32 (state, demonstrator action) pairs
  # supervised per window instead of one, for about the cost of the paper layout's step. One pair per window
  # left MuJoCo and Meta-World with a few thousand labelled states per group in the first two runs
  # (docs/REPRODUCE.md, "levers").
  model: {n_layers: 4, n_heads: 4, d_model: 128, d_ff: 512, obs_emb: 63, act_emb: 63, rew_emb: 2, context_len: 128,
          layout: cached, cached_queries: 32}
  # Equal domain shares, tilted towards the domains furthest from their demonstrators; half the queries
  # drawn anywhere in the task's history so that a fixed offline prompt is not out of distribution; 30 % of
  # the windows from the last tenth of the history, where the context looks like the demonstrator prompt.
  data: {weights: domain, obs_norm: group, independent_query: 0.5, distinct_queries: true, late_windows: 0.3,
         domain_share: {controlgym: 0.75, sinergym: 0.5, industrial_benchmark: 0.75, metadrive: 1.0, kinetix: 1.5,
                        citylearn: 1.5, metaworld: 1.5, mujoco: 1.5}}
  optim: {lr: 1.5e-3, weight_decay: 0.01, warmup_ratio: 0.05, min_lr_ratio: 0.05}
  batch_size: 32
  steps: 4500                      # 0.63 s a step on the fifth run's machine (0.28 s on the fourth's)
  save_every: 500
  log_every: 50
eval: {workers: 2}
expect: {train_step_s: 0.63}
