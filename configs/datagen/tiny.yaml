# Seconds on the CPU: 4 towel episodes in 2 segments. Used by tests and the quickstart.
seed: 0
episodes: 4
episodes_per_segment: 2
episode_steps: 20            # 20 actions, 21 observations (models expect this)
image_size: 64               # models expect 64x64
garments:
  - {kind: towel, weight: 1.0}
policy:
  mix: {random: 0.1, corner_biased: 0.2, flatten_then_fold: 0.2, oracle_sim2real_noise: 0.2, noisy_oracle: 0.2, mixed: 0.1}
  oracle_stop_nc: 0.99
  noisy_oracle_std: 0.1
  sim2real_std: 0.03
  fold_start_nc: 0.95
flat_fraction: 0.25          # one of the four episodes starts flat on average
store_particles: false
compression_level: 3
sim: {garment_params: {resolution: 16}, cloth: {bend_compliance: 2.0e-2}}  # coarse 16x16 towel: CPU-fast; softer bending so it crumples
