# Vintix II as in the paper (appendix B) and the authors' train_config.yaml. Run with torchrun on GPUs:
#   torchrun --nproc-per-node 8 -m flowdpt.cli train --config flowdpt/configs/paper.yaml --data DIR --out runs/paper
model:
  n_layers: 16
  n_heads: 24
  d_model: 1536
  d_ff: 6144
  obs_emb: 767
  act_emb: 767
  rew_emb: 2
  context_len: 4096
  qk_norm: true
  head: flow
  flow_steps: 32
data:
  weights: volume
  obs_norm: task
  num_workers: 8
optim:
  lr: 5.0e-5
  betas: [0.9, 0.99]
  weight_decay: 1.0e-4
  clip_grad: 2.5
  warmup_ratio: 0.006
batch_size: 8          # per GPU; 8 GPUs give the paper's 64
steps: 500000
save_every: 5000
seed: 5
precision: auto        # bf16 autocast on CUDA
