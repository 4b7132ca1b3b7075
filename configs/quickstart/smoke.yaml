# CI's smoke run of the quickstart (tests/test_quickstart.py): every stage, as small as it gets.
datagen: configs/datagen/tiny.yaml
datagen_set: [episodes=2, episode_steps=4]
heldout_set: [seed=1000, episodes=1]
models:
  rssm: {config: configs/worldmodel/rssm-tiny.yaml, steps: 4}
  tssm: {config: configs/worldmodel/tssm-tiny.yaml, steps: 4}
eval: configs/eval/tiny.yaml
eval_set: [steps=3, "sets=[{name: main, episodes: 2, candidates: 2}]", cem.population=32, cem.iterations=2]
agents: [random, oracle]
