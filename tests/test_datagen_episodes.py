"""The simcloth producer: real episodes through the simulator, aligned and deterministic, end to end via the runner."""

import numpy as np
import pytest

from clothwm.config import from_dict
from datagen.config import POLICIES, DatagenConfig

TINY = {
    "seed": 1, "episodes": 2, "episodes_per_segment": 2, "episode_steps": 3, "image_size": 32,
    "flat_fraction": 0.5, "store_particles": True,
    "policy": {"mix": {"random_on_mask": 0.5, "noisy_oracle": 0.5}},
    "sim": {"garment_params": {"resolution": 8}},
}


@pytest.fixture(scope="module")
def segment():
    from datagen.episodes import produce_segment

    cfg = from_dict(DatagenConfig, TINY)
    return cfg, produce_segment(cfg, 0)


def test_fields_shapes_and_alignment(segment):
    from simcloth.metrics import reward

    cfg, seg = segment
    n, t, h = 2, cfg.observations, cfg.image_size
    assert seg["rgb"].shape == (n, t, h, h, 3) and seg["rgb"].dtype == np.uint8
    assert seg["depth"].shape == (n, t, h, h) and seg["mask"].shape == (n, t, h, h)
    assert seg["action"].shape == (n, t - 1, 4) and np.all(np.abs(seg["action"]) <= 1)
    assert seg["particles"].shape[:2] == (n, t)
    assert seg["terminal"][:, -1].all() and not seg["terminal"][:, :-1].any()
    assert {POLICIES[p] for p in seg["policy"].ravel()} <= {"random_on_mask", "noisy_oracle"}
    # observation t and action[t] lead to observation t+1 and reward[t]
    expect = np.asarray(reward(seg["nc"][:, :-1], seg["nc"][:, 1:], seg["action"]))
    np.testing.assert_allclose(seg["reward"], expect, atol=1e-6)
    assert not np.array_equal(seg["rgb"][:, 0], seg["rgb"][:, -1])  # the cloth moved
    assert [p["kind"] for p in seg["garment_params"]] == ["towel", "towel"]


def test_same_seed_same_bytes(segment):
    from datagen.episodes import produce_segment

    cfg, seg = segment
    again = produce_segment(cfg, 0)
    for k, v in seg.items():
        if k != "garment_params":
            np.testing.assert_array_equal(v, again[k], err_msg=k)


def test_datagen_run_with_the_simulator_verifies(tmp_path):
    from datagen.runner import generate
    from datagen.store import open_dataset
    from datagen.verify import verify_dataset

    cfg = from_dict(DatagenConfig, {**TINY, "episodes": 3, "store_particles": False})
    generate(cfg, tmp_path / "ds", progress=False)
    ds = open_dataset(tmp_path / "ds")
    assert ds.num_episodes == 3
    assert verify_dataset(tmp_path / "ds").ok
