"""simcloth: batched Warp cloth with a MuJoCo gripper, a headless renderer and the flattening metrics.

    env = simcloth.make_env("towel", num_envs=8, init="crumpled")
    state = env.reset(jax.random.key(0))
    state = env.step(state, actions)          # (num_envs, 4) in [-1, 1]: one pick-and-place each
"""

import warp as _wp

_wp.config.log_level = _wp.LOG_WARNING  # keep stdout clean (JSON benchmarks, CLIs); warnings still show

from simcloth.env import ClothEnv, EnvConfig, State, env_config, make_env
from simcloth.garments import KINDS

__all__ = ["ClothEnv", "EnvConfig", "State", "KINDS", "env_config", "make_env"]
