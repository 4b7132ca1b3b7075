# Tiny TSSM that runs every code path in seconds on CPU (tests). Same structure as tssm.yaml.
model:
  kind: tssm
  image: {size: 64, inputs: [rgb], outputs: [rgb]}
  encoder: {channels: [4, 8, 8, 16]}
  decoder: {embed: 32, channels: [16, 8, 4]}
  tssm: {d_model: 32, layers: 2, heads: 2, head_dim: 8, ffn: 48, hidden: 32, stoch_size: 8, classes: 4}
  reward: {layers: 2, units: 32}
loss: {kl_scale: 0.1, kl_balance: 0.8, free_nats: 0.0}
optim: {name: adamw, lr: 1.0e-3, eps: 1.0e-5, weight_decay: 1.0e-6, grad_clip: 1000.0}
data: {batch: 2, seq_len: 6, augment: true}
train: {steps: 10, log_every: 2, ckpt_every: 5, keep: 2}
