"""The Gymnasium adapters (simcloth.gym): env checker, seeding, truncation, info, the vector env's autoreset."""

import subprocess
import sys
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import simcloth.gym as sg

# A coarse towel (8 x 8 particles), small images and a coarse metric raster keep every reset/step well under 1 s.
KW = {"garment_params": {"resolution": 8}, "image_size": 32, "coverage_resolution": 64}
SIZE = 32
OBS_KEYS = ("rgb", "depth", "mask")
INFO_KEYS = {"nc": float, "ni": float, "iou": float, "coverage": float, "success": bool, "keypoints_visible": int,
             "clipped": bool, "grasped": int, "step": int}
# small moves near the centre (|a| <= 0.7, so no action penalty) and one place outside the range (clipped)
ACTIONS = np.array([[0.05, 0.0, 0.3, 0.2], [0.0, 0.05, -0.2, 0.1], [-0.05, 0.0, 0.1, -0.3],
                    [0.0, -0.05, 0.2, -0.2], [0.02, 0.02, -0.3, -0.1]], np.float32)


@pytest.fixture(scope="module")
def made():
    """One env through gymnasium.make (so it has a spec), shared by the single-env tests to compile once."""
    env = gymnasium.make(sg.ENV_ID, max_steps=3, render_mode="rgb_array", render_size=SIZE, **KW)
    yield env
    env.close()


@pytest.fixture(scope="module")
def single(made):
    return made.unwrapped


def assert_obs_equal(a, b, where=""):
    assert a.keys() == b.keys(), where
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{where}: {k}")


def test_importing_simcloth_does_not_need_gymnasium():
    code = (
        "import sys\n"
        "sys.modules['gymnasium'] = None  # any 'import gymnasium' now raises ImportError\n"
        "import simcloth\n"
        "try:\n"
        "    import simcloth.gym\n"
        "except ImportError as e:\n"
        "    print('IMPORTERROR', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert 'IMPORTERROR' in out.stdout and 'pip install "clothwm[gym]"' in out.stdout, out.stdout


def test_registered_and_passes_the_env_checker(made):
    assert sg.ENV_ID in gymnasium.registry
    env = made
    assert isinstance(env.unwrapped, sg.ClothGymEnv) and env.unwrapped.max_steps == 3
    assert env.unwrapped.spec is not None and not env.unwrapped.spec.nondeterministic  # so the checker compares obs
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    gym_warnings = [str(w.message) for w in caught if "gymnasium" in w.filename or "WARN" in str(w.message)]
    assert not gym_warnings, gym_warnings
    frame = env.unwrapped.render()
    assert frame.shape == (SIZE, SIZE, 3) and frame.dtype == np.uint8 and frame.std() > 0


def test_spaces(single):
    space = single.observation_space
    assert isinstance(space, gymnasium.spaces.Dict) and set(space.spaces) == set(OBS_KEYS)
    assert space["rgb"].shape == (SIZE, SIZE, 3) and space["rgb"].dtype == np.uint8
    assert space["depth"].shape == (SIZE, SIZE) and space["depth"].dtype == np.float32
    assert space["mask"].shape == (SIZE, SIZE) and space["mask"].dtype == np.uint8 and space["mask"].high.max() == 1
    assert single.action_space == gymnasium.spaces.Box(-1.0, 1.0, (4,), np.float32)


def test_same_seed_same_episode_other_seed_other_episode(single):
    def episode(seed):
        obs, info = single.reset(seed=seed)
        out = [(obs, 0.0, info)]
        for a in ACTIONS[:2]:
            obs, r, _, _, info = single.step(a)
            out.append((obs, r, info))
        return out

    first, again, other = episode(5), episode(5), episode(6)
    for t, ((o1, r1, i1), (o2, r2, i2)) in enumerate(zip(first, again)):
        assert_obs_equal(o1, o2, f"t={t}")
        assert r1 == r2 and i1 == i2, t
    assert not np.array_equal(first[0][0]["rgb"], other[0][0]["rgb"])  # another seed crumples differently
    assert first[0][2]["nc"] != other[0][2]["nc"]


def test_truncation_info_reward_and_options(single):
    obs, info = single.reset(seed=1)
    assert obs in single.observation_space
    assert info.keys() == INFO_KEYS.keys()
    assert info["step"] == 0 and info["clipped"] is False
    assert 0.0 < info["nc"] <= 1.2
    crumpled_obs = obs
    prev_nc = info["nc"]
    for t in range(1, 4):
        obs, reward, terminated, truncated, info = single.step(ACTIONS[t])
        assert obs in single.observation_space
        assert {k: type(v) for k, v in info.items()} == INFO_KEYS
        assert type(reward) is float and terminated is False
        assert truncated is (t == 3), t  # max_steps=3
        assert info["step"] == t
        # the PlaNet-ClothPick reward of simcloth.metrics.reward (|a| <= 0.7 here)
        delta = info["nc"] - prev_nc
        expected = 0.5 if info["nc"] > 0.98 else (-0.5 if delta < 1e-4 and info["nc"] < 1.0 else delta)
        if not (prev_nc > 0.98 and info["nc"] < 0.98):
            assert reward == pytest.approx(expected, abs=1e-6), t
        prev_nc = info["nc"]
    # out-of-range actions are clipped and flagged, and the action penalty applies
    single.reset(seed=1)
    _, reward, _, _, info = single.step(np.array([0.0, 0.0, 1.5, 0.0], np.float32))
    assert info["clipped"] is True and reward == -0.5
    with pytest.raises(ValueError, match="shape"):
        single.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="not finite"):
        single.step(np.array([0.0, np.nan, 0.0, 0.0], np.float32))
    # options: a flat start (no lift-and-drop, so another pose than the crumpled start of the same seed)
    obs, info = single.reset(seed=1, options={"flat": True})
    assert abs(info["nc"] - 1.0) < 0.01
    assert not np.array_equal(obs["depth"], crumpled_obs["depth"])
    assert_obs_equal(single.reset(seed=1, options={"flat": False})[0], crumpled_obs, "flat=False")
    with pytest.raises(ValueError, match="unknown reset option"):
        single.reset(options={"flatt": True})


def test_vector_env_shapes_and_make_vec():
    envs = gymnasium.make_vec(sg.ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", max_steps=4, **KW)
    assert isinstance(envs, sg.ClothVectorEnv) and envs.num_envs == 3 and envs.max_steps == 4
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert envs.observation_space["rgb"].shape == (3, SIZE, SIZE, 3)
    assert envs.observation_space["depth"].shape == (3, SIZE, SIZE)
    assert envs.observation_space["mask"].shape == (3, SIZE, SIZE)
    assert envs.action_space.shape == (3, 4) and envs.single_action_space.shape == (4,)
    assert envs.single_observation_space == sg.observation_space(envs.unwrapped.env.cfg)
    envs.close()


def test_vector_env_equals_single_envs_and_autoresets_next_step():
    """Env i of a 2-env vector (seed 10) follows ClothGymEnv reset with seed 10 + i, through staggered autoresets.

    At resolution 12, as in tests/test_sim.py: there a batch is bit-identical to its envs one by one. (At
    resolution 8 XLA on CPU computes the reset's re-centring 1 ulp differently for 1 and 2 envs.)
    """
    kw = {**KW, "garment_params": {"resolution": 12}}
    vec = sg.ClothVectorEnv(num_envs=2, max_steps=3, render_mode="rgb_array", render_size=SIZE, **kw)
    a_env, b_env = sg.ClothGymEnv(max_steps=3, **kw), sg.ClothGymEnv(max_steps=3, **kw)
    nan = np.full(4, np.nan, np.float32)

    def check(v_out, a_out, b_out, where):
        v_obs = v_out[0]
        assert v_obs in vec.observation_space, where
        for i, out in enumerate((a_out, b_out)):
            obs = out[0]
            assert_obs_equal({k: v_obs[k][i] for k in OBS_KEYS}, obs, f"{where}, env {i}")
            info = out[-1]
            for k in INFO_KEYS:
                assert v_out[-1][k][i] == info[k], f"{where}, env {i}: {k}"
                assert v_out[-1][f"_{k}"][i]
            if len(v_out) == 5 and len(out) == 5:  # a step of both
                assert v_out[1][i] == out[1] and v_out[2][i] == out[2] and v_out[3][i] == out[3], f"{where}, env {i}"

    v = vec.reset(seed=10)
    a, b = a_env.reset(seed=10), b_env.reset(seed=11)
    check(v, a, b, "reset")
    assert not np.array_equal(v[0]["rgb"][0], v[0]["rgb"][1])

    v = vec.step(ACTIONS[:2])
    a, b = a_env.step(ACTIONS[0]), b_env.step(ACTIONS[1])
    check(v, a, b, "step 1")

    # partial reset of env 0 only: env 1 keeps its state
    v = vec.reset(options={"reset_mask": np.array([True, False])})
    a = a_env.reset()
    check(v, a, b, "reset env 0")
    assert list(v[1]["step"]) == [0, 1]

    v = vec.step(ACTIONS[2:4])
    a, b = a_env.step(ACTIONS[2]), b_env.step(ACTIONS[3])
    check(v, a, b, "step 2")
    assert list(v[2]) == [False, False] and list(v[3]) == [False, False]

    v = vec.step(ACTIONS[[4, 0]])
    a, b = a_env.step(ACTIONS[4]), b_env.step(ACTIONS[0])  # b's third action: truncated
    check(v, a, b, "step 3")
    assert list(v[3]) == [False, True] and not v[2].any()

    # next step: env 1 ignores its (NaN) action and is reset; env 0 steps on and truncates
    v = vec.step(np.stack([ACTIONS[1], nan]))
    a, b = a_env.step(ACTIONS[1]), b_env.reset()
    check(v, a, b, "autoreset env 1")
    assert v[1][1] == 0.0 and not v[2][1] and not v[3][1]
    assert list(v[3]) == [True, False] and list(v[4]["step"]) == [3, 0]

    v = vec.step(np.stack([nan, ACTIONS[2]]))
    a, b = a_env.reset(), b_env.step(ACTIONS[2])
    check(v, a, b, "autoreset env 0")
    assert v[1][0] == 0.0 and list(v[4]["step"]) == [0, 1]

    frames = vec.render()
    assert len(frames) == 2 and frames[0].shape == (SIZE, SIZE, 3) and frames[0].dtype == np.uint8
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((3, 4), np.float32))
    vec.close()
