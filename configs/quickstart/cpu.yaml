# The default quickstart: minutes on a 2-core CPU. Tiny towel data, tiny models, 3 live episodes per agent.
datagen: configs/datagen/tiny.yaml
datagen_set: [episodes=8]
heldout_set: [seed=1000, episodes=2]
models:
  rssm: {config: configs/worldmodel/rssm-tiny.yaml, steps: 300}
  tssm: {config: configs/worldmodel/tssm-tiny.yaml, steps: 300}
eval: configs/eval/tiny.yaml
eval_set: [steps=10]
agents: [random, oracle]
