# CPU-scale TSSM for the CPU study of docs/results.md: tssm.yaml's structure and losses (Gaussian latent, NLL
# image and reward heads, AdamW) at a quarter of its widths and 2 layers. Not the dissertation's size.
model:
  kind: tssm
  image: {size: 64, inputs: [rgb], outputs: [rgb]}
  encoder: {channels: [12, 24, 48, 96], kernels: [4, 4, 4, 4], stride: 2, act: elu}
  decoder: {embed: 384, channels: [48, 24, 12], kernels: [5, 5, 6, 6], stride: 2, act: elu, loss: nll, sigma: 0.5}
  tssm: {d_model: 128, layers: 2, heads: 4, head_dim: 32, ffn: 256, hidden: 128, dropout: 0.1, stoch: gaussian,
         stoch_size: 16}
  reward: {layers: 2, units: 128, act: elu, loss: nll}
loss: {kl_scale: 0.1, kl_balance: 0.8, free_nats: 0.0}
optim: {name: adamw, lr: 2.0e-4, lr_end: 1.0e-4, decay_steps: 25000, eps: 1.0e-5, weight_decay: 1.0e-6,
        grad_clip: 1000.0}
data: {batch: 8, seq_len: 16, augment: true, split: train}
train: {steps: 1500, seed: 0, log_every: 50, ckpt_every: 250, keep: 2, max_nonfinite: 20}
