# The `cpu` recipe with Kinetix as an eighth suite (a trained demonstrator per level), and issue 18's levers of
# the fifth to eighth runs: near-demonstrator training contexts (late_windows), queries drawn from the context
# (context_query), retrieved training contexts for Meta-World (nearest_windows, nearest_domains), demonstrator
# prompts read as each group was trained (eval.prompt_select: auto) and actions mixed with the nearest prompt
# state's (eval.retrieval_lambda). Steps were cut to 4,500 to fit a session whose machine ran about 2x slower
# than the fourth run's (docs/REPRODUCE.md has the measured times); the fourth run (seven suites, 12,000 steps)
# took 112 min on its machine. Everything not named here is the `cpu` recipe's (`base`, merged key by key).
base: cpu
name: cpu-kinetix
description: eight suites (cpu + Kinetix), tiny model, retrieved contexts, retrieval-mixed acting; train 33 min + evaluate 36 min + collect (65 min in the fifth run) on 2 CPU cores
suites:
  kinetix: {train_episodes: 50, test_episodes: 10, score_episodes: 5, eval_seeds: 2, online_episodes: 2,
            eval_train_tasks: 6, collect_steps_per_s: 400, eval_steps_per_s: 60}
train:
  # 30 % of the windows from the last tenth of the history, where the context looks like the demonstrator
  # prompt; a quarter of the query states taken from the context itself, so that copying a matching context
  # state's action is rewarded; 30 % of the Meta-World samples with the query's 128 nearest transitions of a
  # 4-window span as the context (REGENT's retrieved context, what eval.prompt_select reads there). Only
  # Meta-World: retrieval names its tasks by their goals, while elsewhere a retrieved sample, one labelled state
  # instead of 32, cost imitation (MuJoCo 0.51 -> 0.45 in the seventh run). Kinetix weighted like the other hard domains.
  data: {late_windows: 0.3, context_query: 0.25, nearest_windows: 0.3, nearest_span: 4, nearest_domains: [metaworld],
         domain_share: {kinetix: 1.5}}
  steps: 4500                      # 0.43 s a step in the eighth run (0.63 s in the fifth's session, 0.28 s in the fourth's)
# Offline prompts of 512 transitions rolled by each task's demonstrator (whole episodes; the end of a collected
# history mixes in noisy CND episodes); on Meta-World the model reads the 128 prompt transitions nearest each
# observation, elsewhere the last 128 (auto: as each group was trained), and its action is mixed with the
# nearest prompt state's, REGENT's interpolation with lambda = 10, chosen on training tasks (docs/REPRODUCE.md,
# sixth to eighth runs).
eval: {retrieval_lambda: 10, prompt_source: demonstrator, prompt_size: 512, prompt_select: auto}
expect: {train_step_s: 0.43}
