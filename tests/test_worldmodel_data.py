"""World-model data layer: dataset -> model alignment, windows across episodes, augmentation, lazy streaming."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from worldmodel import data as wdata
from worldmodel.config import ImageConfig
from worldmodel.synthetic import episodes as synthetic

IMAGE = ImageConfig(size=16, inputs=("rgb", "mask"), outputs=("depth",))


def _encoded(E=3, T=5, size=16):
    """Episodes whose rgb[t, 0, 0, 0] = 10 e + t, action[t, 0] = t / 100, reward[t] = (t + 1) / 100."""
    t = np.arange(T)
    rgb = np.zeros((E, T, size, size, 3), np.uint8)
    rgb[:, :, 0, 0, 0] = 10 * np.arange(E)[:, None] + t
    action = np.zeros((E, T - 1, 4), np.float32)
    action[..., 0] = t[:-1] / 100
    reward = np.broadcast_to((t[1:] / 100).astype(np.float32), (E, T - 1)).copy()
    return {"rgb": rgb, "mask": np.zeros((E, T, size, size), np.uint8),
            "depth": np.full((E, T, size, size), 1.5, np.float32), "action": action, "reward": reward}


def test_alignment_actions_lead_into_observations():
    steps = wdata.to_steps(_encoded(), IMAGE)
    step_in_ep = steps["rgb"][:, 0, 0, 0] % 10
    first = steps["is_first"]
    assert np.array_equal(first, step_in_ep == 0)
    # action INTO o_t is dataset action[t - 1]; reward of arriving at o_t is reward[t - 1] = t / 100
    np.testing.assert_allclose(steps["actions"][~first, 0] * 100, step_in_ep[~first] - 1, atol=1e-4)
    np.testing.assert_allclose(steps["rewards"][~first] * 100, step_in_ep[~first], atol=1e-4)
    assert np.all(steps["actions"][first] == 0) and np.all(steps["rewards"][first] == 0)


def test_windows_span_episodes_with_boundaries_marked():
    steps = wdata.to_steps(_encoded(E=3, T=5), IMAGE)
    w = wdata.gather_windows(steps, np.array([3, 0]), 6)
    ep = w["rgb"][..., 0, 0, 0] // 10
    assert ep[0].tolist() == [0, 0, 1, 1, 1, 1]
    assert w["is_first"][0].tolist() == [False, False, True, False, False, False]
    keyed = wdata.sample_windows(jax.tree.map(jnp.asarray, steps), jax.random.key(0), 64, 6)
    assert keyed["rgb"].shape == (64, 6, 16, 16, 3)
    starts = np.asarray(keyed["rgb"][:, 0, 0, 0, 0]).astype(int)
    assert (starts // 10 * 5 + starts % 10).max() <= 15 - 6  # every window fits in the stream


def test_batch_scaling_and_stacking():
    steps = wdata.to_steps(_encoded(), IMAGE)
    b = wdata.to_batch(wdata.gather_windows(steps, np.array([0]), 4), IMAGE)
    assert b["images"].shape == (1, 4, 16, 16, 4) and b["targets"].shape == (1, 4, 16, 16, 1)
    assert float(b["images"].min()) >= -0.5 and float(b["images"].max()) <= 0.5
    lo, hi = IMAGE.depth_range
    np.testing.assert_allclose(b["targets"], (1.5 - lo) / (hi - lo) - 0.5, atol=1e-6)


def test_goal_image_repeats_over_time():
    eps = _encoded(E=2, T=3)
    eps["goal_rgb"] = np.arange(2 * 16 * 16 * 3, dtype=np.uint8).reshape(2, 16, 16, 3)
    steps = wdata.to_steps(eps, ImageConfig(size=16, inputs=("rgb", "goal_rgb")))
    assert np.array_equal(steps["goal_rgb"][3], eps["goal_rgb"][1])


def test_bad_episode_arrays_name_the_field():
    eps = _encoded()
    with pytest.raises(wdata.DataError, match="'action'"):
        wdata.to_steps(dict(eps, action=eps["action"][:, :-1]), IMAGE)
    with pytest.raises(wdata.DataError, match="'mask'"):
        wdata.to_steps({k: v for k, v in eps.items() if k != "mask"}, IMAGE)
    with pytest.raises(wdata.DataError, match="seq_len"):
        wdata.sample_windows(wdata.to_steps(eps, IMAGE), jax.random.key(0), 2, 100)


@pytest.mark.parametrize("code", range(8))
def test_augmentation_moves_pixels_and_actions_together(code):
    """The pixel under each action's pick and place points keeps its colour after every symmetry."""
    size = 16
    eps = synthetic(n=1, T=4, size=size, seed=code)
    img = ImageConfig(size=size)
    b = wdata.to_batch(wdata.gather_windows(wdata.to_steps(eps, img), np.array([0]), 4), img)
    rng = np.random.default_rng(code)
    pix = np.stack([rng.choice(size * size, 2, replace=False) for _ in range(4)])  # distinct pick/place
    cr = np.stack([pix % size, pix // size], -1).reshape(4, 4)  # (col, row) of pick, then place
    marks = ((cr + rng.uniform(0.05, 0.95, cr.shape)) * 2 / size - 1).astype(np.float32)
    images = np.zeros((1, 4, size, size, 3), np.float32)
    for t in range(4):
        for j, value in ((0, 0.25), (1, 0.5)):
            col, row = np.floor((marks[t, 2 * j:2 * j + 2] + 1) * size / 2).astype(int)
            images[0, t, row, col, 0] = value
    b = dict(b, images=jnp.asarray(images), targets=jnp.asarray(images), actions=jnp.asarray(marks[None]))
    out = wdata.transform(b, jnp.array([code]))
    for t in range(4):
        for j, value in ((0, 0.25), (1, 0.5)):
            col, row = np.floor((np.asarray(out["actions"][0, t, 2 * j:2 * j + 2]) + 1) * size / 2).astype(int)
            assert float(out["images"][0, t, row, col, 0]) == value
            assert float(out["targets"][0, t, row, col, 0]) == value
    assert np.array_equal(np.asarray(out["rewards"]), np.asarray(b["rewards"]))


def test_host_stream_is_deterministic_per_step():
    steps = wdata.to_steps(_encoded(E=4, T=5), IMAGE)
    a = wdata.HostStream(steps, 3, 4, seed=7, start=2)
    b = wdata.HostStream(steps, 3, 4, seed=7, start=0)
    try:
        wa = a.get(2)
        b.get(0), b.get(1)
        wb = b.get(2)
        assert np.array_equal(wa["rgb"], wb["rgb"]) and np.array_equal(wa["is_first"], wb["is_first"])
    finally:
        a.close()
        b.close()


LAZY_IMAGE = ImageConfig(size=16, inputs=("rgb", "mask", "goal_rgb"), outputs=("depth",))


@pytest.fixture(scope="module")
def zarr_dataset(tmp_path_factory):
    """5 episodes of T = 5 in segments of 2 (the last one short), written by datagen's seeded fake producer."""
    runner = pytest.importorskip("datagen.runner")
    from clothwm.config import from_dict
    from datagen.config import DatagenConfig

    try:
        from tests.test_datagen_store import fake_producer
    except ImportError:
        pytest.skip("datagen's fake producer is not importable")
    cfg = from_dict(DatagenConfig, {"seed": 3, "episodes": 5, "episodes_per_segment": 2, "episode_steps": 4,
                                    "image_size": 16})
    path = tmp_path_factory.mktemp("lazy") / "ds"
    runner.generate(cfg, path, producer=fake_producer, progress=False)
    return path


@pytest.mark.parametrize("subset", [None, [1, 3, 4]])
def test_lazy_windows_are_bit_identical_to_in_memory(zarr_dataset, subset, monkeypatch):
    split = "all"
    if subset is not None:  # a split that skips episodes, spread over all three segments
        from datagen.store import Dataset

        monkeypatch.setattr(Dataset, "split", lambda self, name: np.array(subset))
        split = "train"
    steps = wdata.to_steps(wdata.load_dataset(zarr_dataset, split, LAZY_IMAGE), LAZY_IMAGE)
    lazy = wdata.LazySteps(zarr_dataset, split, LAZY_IMAGE, cache=2)  # a tiny cache: episodes get evicted
    n = wdata.num_steps(steps)
    assert wdata.num_steps(lazy) == n and lazy.nbytes == sum(v.nbytes for v in steps.values())
    L = 7  # longer than an episode: windows span two or three episodes
    starts = np.concatenate([np.arange(n - L + 1), [0, n - L, 3, 3]])
    want, got = wdata.gather_windows(steps, starts, L), wdata.gather_windows(lazy, starts, L)
    assert list(got) == list(want)
    for k in want:
        assert (got[k].dtype, got[k].shape) == (want[k].dtype, want[k].shape), k
        assert got[k].tobytes() == want[k].tobytes(), k
    a, b = wdata.HostStream(steps, 3, L, seed=1, start=0), wdata.HostStream(lazy, 3, L, seed=1, start=0)
    try:
        for i in range(3):
            wa, wb = a.get(i), b.get(i)
            assert all(wa[k].tobytes() == wb[k].tobytes() for k in wa)
    finally:
        a.close()
        b.close()


def test_lazy_steps_check_the_image_config(zarr_dataset):
    with pytest.raises(wdata.DataError, match="'rgb'"):
        wdata.LazySteps(zarr_dataset, "all", ImageConfig(size=32))
