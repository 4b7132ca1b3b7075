# CPU-scale RSSM for the CPU study of docs/results.md: rssm.yaml's structure and losses at a quarter of its
# widths (minutes of training on a 2-core CPU). Not a reproduction of PlaNet-ClothPick's size.
model:
  kind: rssm
  image: {size: 64, inputs: [rgb], outputs: [rgb]}
  encoder: {channels: [8, 16, 32, 64], kernels: [4, 4, 4, 4], stride: 2, act: relu}
  decoder: {embed: 256, channels: [32, 16, 8], kernels: [5, 5, 6, 6], stride: 2, act: relu, loss: mse}
  rssm: {deter: 64, stoch: 16, hidden: 64, min_std: 0.1}
  reward: {layers: 2, units: 64, act: relu, loss: mse}
loss: {kl_scale: 1.0, kl_balance: 0.8, free_nats: 1.0, overshooting_distance: 2, overshooting_scale: 0.1,
       overshooting_warmup: 1000}
optim: {name: adam, lr: 1.0e-3, eps: 1.0e-4, grad_clip: 1000.0}
data: {batch: 8, seq_len: 16, augment: true, split: train}
train: {steps: 1500, seed: 0, log_every: 50, ckpt_every: 250, keep: 2, max_nonfinite: 20}
