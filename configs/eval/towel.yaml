# Live evaluation on the PlaNet-ClothPick-like square towel (64x64 particles, 0.40 m).
garment: towel
seed: 100
steps: 20                    # actions per episode
tiers: [0.45, 0.65]          # initial NC: hard < 0.45 <= medium < 0.65 <= easy
sets:
  - {name: main, episodes: 40, candidates: 120, select: spread}
sim: {}                      # simcloth.make_env overrides (must match the data the models were trained on)
cem: {population: 5000, iterations: 100, elite_fraction: 0.1, horizon: 1, action_limit: 0.7}  # ClothMaskPick-MPC in our data's action box
video: {episodes: [0], size: 256, fps: 12, every: 4}
