# The demo's training: the tiny preset with a 64-transition context (more distinct queries per step).
model:
  n_layers: 4
  n_heads: 4
  d_model: 128
  d_ff: 512
  obs_emb: 63
  act_emb: 63
  rew_emb: 2
  context_len: 64
data:
  weights: domain     # equal shares for the two families, whatever their task counts
  obs_norm: group
optim:
  lr: 1.5e-3
  weight_decay: 0.01
  warmup_ratio: 0.05
  min_lr_ratio: 0.05
batch_size: 32
steps: 5500
save_every: 1000
