# The whole system on a 2-core CPU in at most 2 hours: seven suites, one tiny model, held-out tasks of every suite.
# Per-suite budgets: CND episodes per history, evaluation seeds and tasks, and measured costs for --dry-run.
name: cpu
description: seven suites, tiny model, collect + train + evaluate + report in <= 2 h on 2 CPU cores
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
collect: {workers: 2}
train:
  # cached layout, a query state per query copy: 32 labelled states per window instead of one, at about the same cost
  model: {n_layers: 4, n_heads: 4, d_model: 128, d_ff: 512, obs_emb: 63, act_emb: 63, rew_emb: 2, context_len: 128,
          layout: cached, cached_queries: 32}
  # equal domain shares tilted towards the domains furthest from their demonstrators; half the queries drawn anywhere
  # in the history, so a fixed offline prompt is not out of distribution; group obs statistics (held-out tasks have none)
  data: {weights: domain, obs_norm: group, independent_query: 0.5, distinct_queries: true,
         domain_share: {controlgym: 0.75, sinergym: 0.5, industrial_benchmark: 0.75, metadrive: 1.0,
                        citylearn: 1.5, metaworld: 1.5, mujoco: 1.5}}
  optim: {lr: 1.5e-3, weight_decay: 0.01, warmup_ratio: 0.05, min_lr_ratio: 0.05}
  batch_size: 32
  steps: 12000                     # the training that fits the 2-hour budget (about 56 min on 2 cores)
  save_every: 500
  log_every: 50
eval: {workers: 2, prompt_source: dataset}  # prompt: the end of each collected history, the setting its results used
expect: {train_step_s: 0.28}  # measured seconds a step, for --dry-run's estimate
