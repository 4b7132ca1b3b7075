# PlaNet-ClothPick-like towel data: 56,000 episodes x 20 actions = 1.12 M transitions (REFERENCE §3).
seed: 0
episodes: 56000
episodes_per_segment: 128    # one simulator batch per segment; a crash loses at most one batch per worker
episode_steps: 20
image_size: 64
garments:
  - {kind: towel, weight: 1.0}
policy:
  mix: {random: 0.1, corner_biased: 0.2, flatten_then_fold: 0.2, oracle_sim2real_noise: 0.2, noisy_oracle: 0.2, mixed: 0.1}
  oracle_stop_nc: 0.99
  noisy_oracle_std: 0.1
  sim2real_std: 0.03
  fold_start_nc: 0.95
flat_fraction: 0.1
store_particles: false
compression_level: 3
sim: {}
