# Dissertation models td-07-07 / td-23-07: 32 x 32 categorical latents (straight-through).
model:
  kind: tssm
  image: {size: 64, inputs: [rgb], outputs: [rgb]}
  encoder: {channels: [48, 96, 192, 384], kernels: [4, 4, 4, 4], stride: 2, act: elu}
  decoder: {embed: 1536, channels: [192, 96, 48], kernels: [5, 5, 6, 6], stride: 2, act: elu, loss: nll, sigma: 0.5}
  tssm:
    d_model: 600
    layers: 4
    heads: 8
    head_dim: 64
    ffn: 1024
    hidden: 600
    dropout: 0.1
    attn_dropout: 0.0
    stoch: categorical
    stoch_size: 32
    classes: 32
  reward: {layers: 4, units: 400, act: elu, loss: nll}
loss: {kl_scale: 0.1, kl_balance: 0.8, free_nats: 0.0}
optim: {name: adamw, lr: 2.0e-4, lr_end: 1.0e-4, decay_steps: 25000, eps: 1.0e-5, weight_decay: 1.0e-6,
        grad_clip: 1000.0}
data: {batch: 50, seq_len: 50, augment: true, split: train}
train: {steps: 50000, seed: 0, log_every: 100, ckpt_every: 5000, keep: 3, max_nonfinite: 20}
