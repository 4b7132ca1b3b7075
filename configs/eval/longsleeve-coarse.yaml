# Live evaluation of the CPU long-sleeve study (docs/results.md): the coarse shirt of
# configs/datagen/longsleeve-coarse.yaml, 40 episodes spread over difficulty plus LaGarNet's 30 hard trials,
# 10 actions, the CPU study's reduced CEM (1000 x 10) in the data's action box.
garment: longsleeve
seed: 101
steps: 10
tiers: [0.45, 0.65]
sets:
  - {name: main, episodes: 40, candidates: 120, select: spread}
  - {name: hard, episodes: 30, candidates: 150, select: hardest}  # the 30 lowest initial NC, as longsleeve.yaml
sim: {garment_params: {spacing: 0.02}}  # as configs/datagen/longsleeve-coarse.yaml
cem: {population: 1000, iterations: 10, elite_fraction: 0.1, horizon: 1, action_limit: 0.7}
video: {episodes: [0], size: 192, fps: 8, every: 6}
