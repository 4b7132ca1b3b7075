# The dissertation's garment at CPU scale (docs/results.md): a coarse long-sleeve shirt (spacing 2 cm, 1,348
# particles in two layers instead of ~3.5k), 64 episodes in segments of 16. Otherwise as longsleeve.yaml.
seed: 0
episodes: 64
episodes_per_segment: 16
episode_steps: 20
image_size: 64
garments:
  - {kind: longsleeve, weight: 1.0}
policy:
  mix: {random: 0.1, corner_biased: 0.2, flatten_then_fold: 0.2, oracle_sim2real_noise: 0.2, noisy_oracle: 0.2, mixed: 0.1}
  oracle_stop_nc: 0.99
  noisy_oracle_std: 0.1
  sim2real_std: 0.03
  fold_start_nc: 0.95
flat_fraction: 0.1
store_particles: false
compression_level: 3
sim: {garment_params: {spacing: 0.02}}
