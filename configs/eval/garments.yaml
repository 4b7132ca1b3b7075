# Live evaluation on every garment type: one spread set per garment (each set is one simulator batch).
garment: towel
seed: 102
steps: 20
tiers: [0.45, 0.65]
sets:
  - {name: towel, garment: towel, episodes: 40, candidates: 120}
  - {name: tshirt, garment: tshirt, episodes: 40, candidates: 120}
  - {name: longsleeve, garment: longsleeve, episodes: 40, candidates: 120}
  - {name: trousers, garment: trousers, episodes: 40, candidates: 120}
  - {name: dress, garment: dress, episodes: 40, candidates: 120}
sim: {}
cem: {population: 5000, iterations: 100, elite_fraction: 0.1, horizon: 1, action_limit: 0.7}
video: {episodes: [0], size: 256, fps: 12, every: 4}
