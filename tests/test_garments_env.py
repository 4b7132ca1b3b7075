"""Every garment kind end to end in the env: build (coarse), crumpled reset, one pick-and-place, sane outputs."""

import jax
import numpy as np
import pytest

import simcloth
from simcloth.garments import KINDS

# Coarse meshes keep each kind to a few seconds on CPU. 0.025 m is about the coarsest spacing the default dress
# accepts (its neck must leave 4 spacings of strap: 0.13 <= 0.24 - 4 * spacing).
COARSE = {"towel": {"resolution": 12}}
SPACING = 0.025
SIZE = 64


@pytest.mark.parametrize("kind", KINDS)
def test_garment_resets_crumpled_and_steps(kind):
    params = COARSE.get(kind, {"spacing": SPACING})
    env = simcloth.make_env(kind, num_envs=1, init="crumpled", garment_params=params)
    n = env.num_particles
    s = env.reset(jax.random.key(0))

    def check(state, when):
        x = np.asarray(state.x)
        assert x.shape == (1, n, 3), when
        assert np.all(np.isfinite(x)), when
        assert x[..., 2].min() >= 0.0, when  # nothing sinks through the table
        nc = float(state.metrics["nc"][0])
        assert 0.0 < nc <= 1.2, f"{when}: NC {nc}"
        assert state.obs["rgb"].shape == (1, SIZE, SIZE, 3) and state.obs["rgb"].dtype == np.uint8, when
        assert state.obs["depth"].shape == (1, SIZE, SIZE) and state.obs["depth"].dtype == np.float32, when
        assert state.obs["mask"].shape == (1, SIZE, SIZE) and state.obs["mask"].dtype == np.uint8, when
        assert int(np.asarray(state.obs["mask"]).sum()) > 0, f"{when}: empty cloth mask"
        for key in ("coverage", "ni", "iou", "reward"):
            assert np.all(np.isfinite(np.asarray(state.metrics[key]))), f"{when}: {key}"
        assert 0 <= int(state.metrics["keypoints_visible"][0]) <= len(env.keypoint_names), when

    check(s, "reset")
    assert s.goal["rgb"].shape == (1, SIZE, SIZE, 3) and int(np.asarray(s.goal["mask"]).sum()) > 0
    assert int(s.info["sim_steps"][0]) > 0  # the lift-and-drop ran

    # Pick on cloth for sure: a particle that is the highest within the jaw's reach (so the jaw descends onto it)
    # and low enough for the grasp height not to be clamped; place a fixed offset away along +u.
    x0 = np.asarray(s.x[0])
    reach = 0.5 * env.cfg.gripper.open_gap
    d = np.linalg.norm(x0[:, None, :2] - x0[None, :, :2], axis=-1)
    local_top = ~np.any((d < reach) & (x0[None, :, 2] > x0[:, None, 2]), axis=1) & (x0[:, 2] < 0.05)
    assert local_top.any()
    centre = x0[:, :2].mean(axis=0)
    i = np.flatnonzero(local_top)[np.argmin(np.linalg.norm(x0[local_top, :2] - centre, axis=1))]
    pick = np.asarray(env.camera.point_to_uv(np.array([*x0[i, :2], 0.0], np.float32)))  # table point under it
    place = pick + np.array([0.15, 0.0], np.float32)
    s2 = env.step(s, np.concatenate([pick, place])[None])
    check(s2, "step")
    assert int(s2.info["step"][0]) == 1
    assert int(s2.info["grasped"][0]) > 0, "the jaw closed on no particle"
    assert not bool(s2.info["clipped"][0])
    assert -0.5 <= float(s2.metrics["reward"][0]) <= 0.5
    # the jaw ends at rest over the place point, at the retreat height
    tip = np.asarray(s2.info["gripper_tip"][0])
    place_xy = np.asarray(env.camera.uv_to_table(place))[:2]
    assert np.linalg.norm(tip[:2] - place_xy) < 2e-3
    assert abs(tip[2] - env.cfg.gripper.retreat_height) < 2e-3
    assert np.abs(np.asarray(s2.x) - np.asarray(s.x)).max() > 1e-3  # the cloth was moved

    # stored positions set on the reset state reproduce the stepped state's observation and metrics
    s3 = env.set_state(s, np.asarray(s2.x))
    np.testing.assert_array_equal(np.asarray(s3.obs["rgb"]), np.asarray(s2.obs["rgb"]))
    for key in ("coverage", "nc", "iou", "keypoints_visible", "success"):
        np.testing.assert_array_equal(np.asarray(s3.metrics[key]), np.asarray(s2.metrics[key]), err_msg=key)
    # NI is computed eagerly here and fused under jit in step: equal to float rounding
    np.testing.assert_allclose(np.asarray(s3.metrics["ni"]), np.asarray(s2.metrics["ni"]), rtol=0, atol=1e-5)


def test_docs_table_every_config_field_once():
    """docs/simcloth.md has one table per config section listing exactly the dataclass's fields."""
    import ast
    import dataclasses
    import re
    from pathlib import Path

    from simcloth.camera import CameraConfig
    from simcloth.cloth import ClothConfig
    from simcloth.env import CrumpleConfig, EnvConfig, RandomizeConfig
    from simcloth.gripper import GripperConfig
    from simcloth.render import RenderConfig

    text = (Path(__file__).resolve().parents[1] / "docs" / "simcloth.md").read_text()
    sections = {m.group(1): m.end() for m in re.finditer(r"^### `(\w+)`.*$", text, flags=re.MULTILINE)}
    for cls in (EnvConfig, ClothConfig, GripperConfig, RenderConfig, RandomizeConfig, CrumpleConfig, CameraConfig):
        assert cls.__name__ in sections, f"no '### `{cls.__name__}`' section"
        body = re.split(r"^#", text[sections[cls.__name__]:], maxsplit=1, flags=re.MULTILINE)[0]
        rows = re.findall(r"^\| `(\w+)` \|", body, flags=re.MULTILINE)
        fields = [f.name for f in dataclasses.fields(cls)]
        assert sorted(rows) == sorted(fields), f"{cls.__name__}: documented {rows}, fields {fields}"
        for f in dataclasses.fields(cls):  # the documented default is the real one
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            row = re.search(rf"^\| `{f.name}` \| `([^`]*)` \|", body, flags=re.MULTILINE).group(1)
            if not dataclasses.is_dataclass(default):
                got = ast.literal_eval(row.replace("true", "True").replace("false", "False"))
                assert got == default, f"{cls.__name__}.{f.name}: documented {got!r}, default {default!r}"
