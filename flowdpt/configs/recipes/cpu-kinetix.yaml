# The `cpu` recipe with Kinetix as an eighth suite (a trained demonstrator per level), and issue 18's levers of
# the fifth to seventh runs: near-demonstrator training contexts (late_windows), queries drawn from the context
# (context_query), retrieved training contexts (nearest_windows), demonstrator prompts read by retrieval
# (eval.prompt_select: nearest) and actions mixed with the nearest prompt state's (eval.retrieval_lambda).
# Steps were cut to 4,500 to fit a session whose machine ran about 2x slower than the fourth run's
# (docs/REPRODUCE.md, fifth run, has the measured times); the fourth run (seven suites, 12,000 steps) took
# 112 min on its machine. Everything not named here is the `cpu` recipe's (`base`, merged key by key).
base: cpu
name: cpu-kinetix
description: eight suites (cpu + Kinetix), tiny model, retrieved contexts, retrieval-mixed acting; about 3 h on the fifth run's 2 CPU cores
suites:
  kinetix: {train_episodes: 50, test_episodes: 10, score_episodes: 5, eval_seeds: 2, online_episodes: 2,
            eval_train_tasks: 6, collect_steps_per_s: 400, eval_steps_per_s: 60}
train:
  # 30 % of the windows from the last tenth of the history, where the context looks like the demonstrator
  # prompt; a quarter of the query states taken from the context itself, so that copying a matching context
  # state's action is rewarded; 30 % of the samples with the query's 128 nearest transitions of a 4-window
  # span as the context (REGENT's retrieved context, what eval.prompt_select: nearest shows); Kinetix weighted
  # like the other hard domains.
  data: {late_windows: 0.3, context_query: 0.25, nearest_windows: 0.3, nearest_span: 4,
         domain_share: {kinetix: 1.5}}
  steps: 4500                      # 0.63 s a step on the fifth run's machine (0.28 s on the fourth's)
# Offline prompts of 512 transitions rolled by each task's demonstrator (whole episodes; the end of a collected
# history mixes in noisy CND episodes); the model reads the 128 prompt transitions nearest each observation, and
# its action is mixed with the nearest prompt state's, REGENT's interpolation with lambda = 10, chosen on
# training tasks (docs/REPRODUCE.md, sixth and seventh runs).
eval: {retrieval_lambda: 10, prompt_source: demonstrator, prompt_size: 512, prompt_select: nearest}
expect: {train_step_s: 0.63}
