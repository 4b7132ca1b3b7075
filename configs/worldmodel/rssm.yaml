# PlaNet-ClothPick's RSSM (REFERENCE §4): GRU belief 200, Gaussian z 30 (softplus std + 0.1), embedding 1024.
# With 3 image channels the encoder has 690,144 and the decoder 3,795,555 parameters; with 6 channels in and out
# (e.g. image.inputs/outputs = [rgb, goal_rgb]) the counts are Table 3.1's (total 5,134,815).
model:
  kind: rssm
  image: {size: 64, inputs: [rgb], outputs: [rgb]}
  encoder: {channels: [32, 64, 128, 256], kernels: [4, 4, 4, 4], stride: 2, act: relu}
  decoder: {embed: 1024, channels: [128, 64, 32], kernels: [5, 5, 6, 6], stride: 2, act: relu, loss: mse}
  rssm: {deter: 200, stoch: 30, hidden: 200, min_std: 0.1}
  reward: {layers: 2, units: 200, act: relu, loss: mse}
loss:
  kl_scale: 1.0
  kl_balance: 0.8
  free_nats: 1.0
  overshooting_distance: 2
  overshooting_scale: 0.1
  overshooting_warmup: 10000
optim: {name: adam, lr: 1.0e-3, eps: 1.0e-4, grad_clip: 1000.0}
data: {batch: 50, seq_len: 50, augment: true, split: train}
train: {steps: 50000, seed: 0, log_every: 100, ckpt_every: 5000, keep: 3, max_nonfinite: 20}
