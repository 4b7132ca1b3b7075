# Seconds on the CPU: 3 coarse towels (16x16, as configs/datagen/tiny.yaml), 6 actions, a small CEM.
garment: towel
seed: 100
steps: 6
tiers: [0.45, 0.65]
sets:
  - {name: main, episodes: 3, candidates: 8, select: spread}
sim: {garment_params: {resolution: 16}, cloth: {bend_compliance: 2.0e-2}}  # as configs/datagen/tiny.yaml
cem: {population: 200, iterations: 4, elite_fraction: 0.1, horizon: 1, action_limit: 0.7}
video: {episodes: [0], size: 128, fps: 8, every: 8}
