# The full-size pipeline on one GPU: the towel dataset, PlaNet-ClothPick's RSSM and the dissertation's TSSM,
# 40 live episodes with the full CEM (5000 x 100). Hours, not minutes; every stage resumes.
datagen: configs/datagen/towel.yaml
datagen_set: []
heldout_set: [seed=1000, episodes=256]
models:
  rssm: {config: configs/worldmodel/rssm.yaml, steps: 50000}
  tssm: {config: configs/worldmodel/tssm.yaml, steps: 50000}
eval: configs/eval/towel.yaml
eval_set: []
agents: [random, random_on_mask, oracle]
