# The `cpu` recipe with Kinetix as an eighth suite (a trained demonstrator per level), and issue 18's levers of
# the fifth to eleventh runs: near-demonstrator training contexts (late_windows), queries drawn from the context
# (context_query), retrieved training contexts for Meta-World (nearest_windows, nearest_domains), demonstrator
# prompts read as each group was trained (eval.prompt_select: auto) and actions mixed with the nearest prompt
# state's (eval.retrieval_lambda). Steps were cut to 4,500 to fit a session whose machine ran about 2x slower
# than the fourth run's (docs/REPRODUCE.md has the measured times); the fourth run (seven suites, 12,000 steps)
# took 112 min on its machine. Everything not named here is the `cpu` recipe's (`base`, merged key by key).
base: cpu
name: cpu-kinetix
description: eight suites (cpu + Kinetix), tiny model, retrieved contexts, retrieval-mixed acting (its mix chosen per suite on training tasks); collect 24-38 + train 21-35 + evaluate 21-31 min on 2 CPU cores (measured; from a clean clone as it ships 65.5 and 87.9 min on two machines, 95.5 min on a slower one before the per-suite mix, docs/REPRODUCE.md)
suites:
  kinetix: {train_episodes: 50, test_episodes: 10, score_episodes: 5, eval_seeds: 2, online_episodes: 2,
            eval_train_tasks: 6, collect_steps_per_s: 400, eval_steps_per_s: 60}
  # a whole 729-hour window as the offline prompt (eval.prompt_size 512 covered 70 % of it; the paper's prompt
  # is 2,500 transitions): the window's data is the task, so the last 30 % of the month had nothing to read
  citylearn: {prompt_size: 729}
  # the action mix of the prompted jobs where the suite's training tasks chose another than eval's lambda = 10
  # (scripts/choose_retrieval_mix.py on the eleventh run, candidates 0, 0.1, 1, 10; docs/REPRODUCE.md): the
  # model alone on Industrial Benchmark, whose hidden state makes the nearest prompt state's action wrong
  # (0.75 -> 0.84), nearly Retrieve and Play on ControlGym and SinerGym, whose prompts replay (0.97 -> 1.00,
  # 0.83 -> 1.07)
  industrial_benchmark: {retrieval_lambda: 0}
  controlgym: {retrieval_lambda: 0.1}
  sinergym: {retrieval_lambda: 0.1}
train:
  # 30 % of the windows from the last tenth of the history, where the context looks like the demonstrator
  # prompt; a quarter of the query states taken from the context itself, so that copying a matching context
  # state's action is rewarded; 30 % of the Meta-World samples with the query's 128 nearest transitions of a
  # 4-window span as the context (REGENT's retrieved context, what eval.prompt_select reads there). Only
  # Meta-World: retrieval names its tasks by their goals, while elsewhere a retrieved sample, one labelled state
  # instead of 32, cost imitation (MuJoCo 0.51 -> 0.45 in the seventh run). MuJoCo's share doubled, taken from
  # the domains that were at their demonstrators (ControlGym, SinerGym, Kinetix's training levels): its 21 groups
  # were still learning at 4,500 steps, and the tenth run raised its held-out score 0.47 -> 0.55 this way.
  data: {late_windows: 0.3, context_query: 0.25, nearest_windows: 0.3, nearest_span: 4, nearest_domains: [metaworld],
         domain_share: {kinetix: 1.25, mujoco: 3.0, controlgym: 0.5, sinergym: 0.25}}
  steps: 4500                      # 0.37 s a step in the tenth run, 0.43-0.46 in the eighth and ninth, 0.63 in the fifth
# Offline prompts of 512 transitions rolled by each task's demonstrator (whole episodes; the end of a collected
# history mixes in noisy CND episodes); on Meta-World the model reads the 128 prompt transitions nearest each
# observation, elsewhere the last 128 (auto: as each group was trained), and its action is mixed with the
# nearest prompt state's, REGENT's interpolation with lambda = 10, chosen on training tasks (docs/REPRODUCE.md,
# sixth to eighth runs).
eval: {retrieval_lambda: 10, prompt_source: demonstrator, prompt_size: 512, prompt_select: auto}
expect: {train_step_s: 0.43}
