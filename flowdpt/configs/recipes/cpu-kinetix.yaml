# The `cpu` recipe plus Kinetix (eight suites), with the data and prompt levers that make the context matter;
# everything not named here is `cpu`'s (`base`, merged key by key). Measured runs: docs/runs/.
base: cpu
name: cpu-kinetix
description: eight suites (cpu + Kinetix), tiny model, retrieved contexts, Kinetix augmented, retrieval-mixed acting (its mix chosen per suite on training tasks); about 104 min on 2 CPU cores (measured from a clean clone, docs/REPRODUCE.md)
suites:
  kinetix: {train_episodes: 50, test_episodes: 10, score_episodes: 5, eval_seeds: 2, online_episodes: 2,
            eval_train_tasks: 6, collect_steps_per_s: 400, eval_steps_per_s: 60}
  # CityLearn's offline prompt is one whole 729-hour window: the month's data is the task, so a shorter prompt misses part of it
  citylearn: {prompt_size: 729}
  # per-suite action mix, chosen on training tasks (scripts/choose_retrieval_mix.py): the model alone where the
  # nearest prompt state's action is wrong (hidden state), nearly the prompt's own actions where prompts replay
  industrial_benchmark: {retrieval_lambda: 0}
  controlgym: {retrieval_lambda: 0.1}
  sinergym: {retrieval_lambda: 0.1}
train:
  # late_windows: 30 % of windows from the history's last tenth, where a context looks like a demonstrator prompt
  # context_query: a quarter of the query states taken from the context, so copying a matching state is rewarded
  # nearest_*: 30 % of Meta-World and Kinetix samples get the query's 128 nearest transitions (of a 4-window span)
  #   as context, as prompt_select reads them at evaluation; not elsewhere, since there it costs imitation
  # augment: half of the Kinetix samples seen through a random orthogonal map of the observations and a signed
  #   permutation of the actions, so the query alone no longer names the level and copying the retrieved
  #   neighbours' actions is what pays (the model alone then reads Kinetix prompts)
  # domain_share: MuJoCo's share doubled (still learning at 4,500 steps), taken from domains already at their
  #   demonstrators; Kinetix's doubled, since augmented levels need the steps (training levels online episode 1
  #   0.79 -> 1.00), taken from CityLearn, whose training months stay at 0.69-0.73 from 1,500 to 4,500 steps
  data: {late_windows: 0.3, context_query: 0.25, nearest_windows: 0.3, nearest_span: 4,
         nearest_domains: [metaworld, kinetix], augment: 0.5, augment_domains: [kinetix],
         domain_share: {kinetix: 2.5, citylearn: 0.75, mujoco: 3.0, controlgym: 0.5, sinergym: 0.25}}
  steps: 4500                      # keeps collect + train + evaluate within 2 hours on 2 cores
# Offline prompts: 512 transitions rolled by the demonstrator (a collected history's end mixes in noisy episodes);
# prompt_select auto reads them as each group was trained; actions mixed with the nearest prompt state's (lambda 10)
eval: {retrieval_lambda: 10, prompt_source: demonstrator, prompt_size: 512, prompt_select: auto}
expect: {train_step_s: 0.46}  # measured seconds a step, for --dry-run's estimate
