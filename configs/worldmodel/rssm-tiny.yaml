# Tiny RSSM that runs every code path in seconds on CPU (tests). Same structure as rssm.yaml.
model:
  kind: rssm
  image: {size: 64, inputs: [rgb], outputs: [rgb]}
  encoder: {channels: [4, 8, 8, 16]}
  decoder: {embed: 32, channels: [16, 8, 4]}
  rssm: {deter: 16, stoch: 4, hidden: 16, min_std: 0.1}
  reward: {layers: 2, units: 16}
loss: {kl_scale: 1.0, kl_balance: 0.8, free_nats: 1.0, overshooting_distance: 2, overshooting_scale: 0.1,
       overshooting_warmup: 4}
optim: {name: adam, lr: 1.0e-3, eps: 1.0e-4, grad_clip: 1000.0}
data: {batch: 2, seq_len: 6, augment: true}
train: {steps: 10, log_every: 2, ckpt_every: 5, keep: 2}
