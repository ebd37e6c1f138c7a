# The authors' scale: the 928M-parameter model, context 4096, batch 64 over 8 GPUs, 500k steps. Run the train
# stage with torchrun on a GPU node:
#   flowdpt reproduce --recipe paper --out runs/paper --stage collect            (or shard it, see docs/REPRODUCE.md)
#   torchrun --nproc-per-node 8 -m flowdpt.cli reproduce --recipe paper --out runs/paper --stage train
#   flowdpt reproduce --recipe paper --out runs/paper --stage evaluate --stage report
name: paper
description: the paper's model and data volume (suites installed here); training on 8 H100s
suites:
  industrial_benchmark: {train_episodes: 1000, test_episodes: 20, score_episodes: 20, eval_seeds: 4,
                         online_episodes: 10, collect_steps_per_s: 8000, eval_steps_per_s: 150}
  controlgym: {train_episodes: 1000, test_episodes: 20, score_episodes: 20, eval_seeds: 4, online_episodes: 10,
               collect_steps_per_s: 15000, eval_steps_per_s: 150}
  mujoco: {train_episodes: 1000, test_episodes: 20, score_episodes: 20, eval_seeds: 4, online_episodes: 10,
           collect_steps_per_s: 6000, eval_steps_per_s: 150}
  metaworld: {tasks: "metaworld/*,metaworld-ml1/*", train_episodes: 1000, test_episodes: 20, score_episodes: 20,
              eval_seeds: 4, online_episodes: 10, collect_steps_per_s: 2000, eval_steps_per_s: 150}
  citylearn: {train_episodes: 100, test_episodes: 5, score_episodes: 5, eval_seeds: 4, online_episodes: 5,
              collect_steps_per_s: 400, eval_steps_per_s: 100}
  metadrive: {train_episodes: 500, test_episodes: 10, score_episodes: 10, eval_seeds: 4, online_episodes: 10,
              collect_steps_per_s: 300, eval_steps_per_s: 100}
  sinergym: {train_episodes: 60, test_episodes: 3, score_episodes: 3, eval_seeds: 4, online_episodes: 5,
             collect_steps_per_s: 900, eval_steps_per_s: 120}
collect: {workers: 16}
train:
  model: {n_layers: 16, n_heads: 24, d_model: 1536, d_ff: 6144, obs_emb: 767, act_emb: 767, rew_emb: 2,
          context_len: 4096}
  data: {weights: volume, obs_norm: task, num_workers: 8}
  optim: {lr: 5.0e-5, betas: [0.9, 0.99], weight_decay: 1.0e-4, clip_grad: 2.5, warmup_ratio: 0.006}
  batch_size: 8
  steps: 500000
  save_every: 5000
  precision: auto
eval: {workers: 16, prompt_size: 2500, prompt_source: dataset}
# train_step_s is an estimate, not a measurement: 6 x 928M params x 64 x 4098 tokens = 1.46 PFLOP a step, on
# 8 H100s (989 TFLOP/s bf16 each) at about 30 % MFU.
expect: {train_step_s: 0.6, device: "8 x H100 (training); 16 CPU cores (collection, evaluation)", gpu_count: 8}
