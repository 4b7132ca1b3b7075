# Live evaluation of the CPU study (docs/results.md): the coarse 16x16 towel of configs/datagen/tiny.yaml,
# 40 episodes spread over difficulty, 10 actions, a reduced CEM (1000 x 10) that a 2-core CPU plans in seconds.
garment: towel
seed: 100
steps: 10
tiers: [0.45, 0.65]
sets:
  - {name: main, episodes: 40, candidates: 120, select: spread}
sim: {garment_params: {resolution: 16}, cloth: {bend_compliance: 2.0e-2}}  # as configs/datagen/tiny.yaml
cem: {population: 1000, iterations: 10, elite_fraction: 0.1, horizon: 1, action_limit: 0.7}
video: {episodes: [0], size: 192, fps: 8, every: 6}
