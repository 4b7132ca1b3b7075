# Live evaluation on the long-sleeve shirt: a spread set plus LaGarNet's 30 hard trials (lowest initial NC).
garment: longsleeve
seed: 101
steps: 20
tiers: [0.45, 0.65]
sets:
  - {name: main, episodes: 40, candidates: 120, select: spread}
  - {name: hard, episodes: 30, candidates: 150, select: hardest}
sim: {}
cem: {population: 5000, iterations: 100, elite_fraction: 0.1, horizon: 1, action_limit: 0.7}
video: {episodes: [0], size: 256, fps: 12, every: 4}
