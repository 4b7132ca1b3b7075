"""Agents, the world-model planner and the live evaluation on the tiny eval set (CPU)."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clothwm.config import ConfigError
from planners import cli
from planners.agents import make_agent
from planners.cem import RANK_MAX_ENVS, CEMConfig, on_mask
from planners.config import load_config as eval_config
from planners.evaluate import evaluate, observation
from planners.mpc import History, PlannerError, WorldModelPlanner
import simcloth
from simcloth.video import read_mp4
from worldmodel.config import load_config
from worldmodel.models import build_model
from worldmodel.synthetic import episodes as synthetic
from worldmodel.train import train

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "eval" / "tiny.yaml"
SMALL_CEM = CEMConfig(population=64, iterations=3)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Tiny RSSM and TSSM checkpoints (2 updates on synthetic 64px episodes)."""
    root = tmp_path_factory.mktemp("runs")
    eps = synthetic(n=3, T=7, size=64, seed=0)
    for kind in ("rssm", "tssm"):
        train(load_config(ROOT / "configs" / "worldmodel" / f"{kind}-tiny.yaml"), eps, root / kind, steps=2,
              progress=False)
    return root


def _history_inputs(planner, n_envs=2, steps=3, window=5, seed=0):
    eps = synthetic(n=n_envs, T=steps, size=64, seed=seed)
    hist = History(window)
    obs = lambda t: {k: eps[k][:, t] for k in ("rgb", "depth", "mask")}
    hist.reset(planner.images(obs(0)))
    for t in range(1, steps):
        hist.append(eps["action"][:, t - 1], planner.images(obs(t)))
    return (*hist.arrays(), jnp.asarray(eps["mask"][:, -1]))


def test_tssm_planner_takes_the_kernels_on_a_cuda_gpu_only():
    """The plan lowered for CUDA (possible without a GPU) runs the candidates through the fused Pallas kernels;
    lowered for this CPU it does not (their equality with XLA: test_worldmodel_context_attention, _add_norm)."""
    cfg = load_config(ROOT / "configs" / "worldmodel" / "tssm-tiny.yaml")
    planner = WorldModelPlanner(build_model(cfg.model), cfg, SMALL_CEM, window=5)
    traced = planner._plan.trace(planner._params, *_history_inputs(planner), jax.random.split(jax.random.key(0), 2),
                                 None)
    cuda = traced.lower(lowering_platforms=("cuda",)).as_text()
    for kernel in ("add_norm", "context_attention"):
        assert f'name = "{kernel}"' in cuda
    assert "triton" not in traced.lower().as_text()


def test_planner_selects_elites_by_rank_on_a_cuda_gpu_for_few_envs_only():
    """Up to RANK_MAX_ENVS envs the CUDA plan has no top_k sort (planners.cem.top_k_by_rank); beyond, it does."""
    cfg = load_config(ROOT / "configs" / "worldmodel" / "rssm-tiny.yaml")
    planner = WorldModelPlanner(build_model(cfg.model), cfg, SMALL_CEM, window=5)
    for envs in (1, RANK_MAX_ENVS + 1):
        traced = planner._plan.trace(planner._params, *_history_inputs(planner, n_envs=envs),
                                     jax.random.split(jax.random.key(0), envs), None)
        assert ("top_k" in traced.lower(lowering_platforms=("cuda",)).as_text()) is (envs > RANK_MAX_ENVS)


@pytest.mark.parametrize("kind", ["rssm", "tssm"])
def test_planner_batched_equals_one_by_one_and_is_keyed(kind):
    cfg = load_config(ROOT / "configs" / "worldmodel" / f"{kind}-tiny.yaml")
    planner = WorldModelPlanner(build_model(cfg.model), cfg, SMALL_CEM, window=5)
    img, act, first, masks = _history_inputs(planner)
    assert first.tolist() == [[False, False, True, False, False]] * 2  # history at the window's end
    key = jax.random.key(0)
    both = planner.plan(img, act, first, masks, key)
    keys = jax.random.split(key, 2)
    for e in range(2):
        one = planner._plan(planner._params, img[e:e + 1], act[e:e + 1], first[e:e + 1], masks[e:e + 1],
                            keys[e:e + 1], jnp.zeros((1, 1, 4)))
        np.testing.assert_allclose(both.plans[e], np.asarray(one[0])[0], atol=1e-5)
    again = planner.plan(img, act, first, masks, key)
    np.testing.assert_array_equal(both.actions, again.actions)
    other = planner.plan(img, act, first, masks, jax.random.key(1))
    assert not np.array_equal(both.actions, other.actions)
    assert both.imagined.shape == (2, 64, 64, 3) and both.imagined.dtype == np.uint8
    assert all(bool(on_mask(masks[e], jnp.asarray(both.actions[e:e + 1, :2]))[0]) for e in range(2))


def test_history_is_padded_in_front_and_truncated_to_the_window():
    h = History(3)
    h.reset(jnp.zeros((1, 2, 2, 1)))
    img, act, first = h.arrays()
    assert img.shape == (1, 3, 2, 2, 1) and first.tolist() == [[False, False, True]]
    for i in range(4):
        h.append(np.full((1, 4), i + 1.0), jnp.full((1, 2, 2, 1), float(i + 1)))
    img, act, first = h.arrays()
    assert first.tolist() == [[True, False, False]]
    assert act[0, :, 0].tolist() == [2.0, 3.0, 4.0] and float(img[0, -1].max()) == 4.0


def test_missing_and_mismatched_checkpoints_are_clear_errors(runs, tmp_path):
    cfg = eval_config(TINY)
    from planners.evalset import env_for

    env = env_for(cfg, 0, 1)
    with pytest.raises(PlannerError, match="does not exist"):
        make_agent(f"m={tmp_path / 'nope'}", env, SMALL_CEM, 7)
    (tmp_path / "empty").mkdir()
    with pytest.raises(PlannerError, match="not a run directory"):
        make_agent(f"m={tmp_path / 'empty'}", env, SMALL_CEM, 7)
    env32 = env_for(eval_config(TINY, ["sim.image_size=32"]), 0, 1)
    with pytest.raises(PlannerError, match="64px"):
        make_agent(f"m={runs / 'rssm'}", env32, SMALL_CEM, 7)
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("bogus", env, SMALL_CEM, 7)


@pytest.mark.parametrize("kind", ["rssm", "tssm"])
def test_mpc_agent_can_plan_in_bfloat16_from_a_float32_checkpoint(runs, kind):
    env = simcloth.make_env("towel", num_envs=2, garment_params={"resolution": 8})
    obs = observation(env.reset(jax.random.key(0)))
    acts = {}
    for dtypes in (("checkpoint", "checkpoint"), ("bfloat16", "checkpoint"), ("bfloat16", "bfloat16")):
        cfg = eval_config(TINY, [f"compute_dtype={dtypes[0]}", f"activation_dtype={dtypes[1]}"])
        agent = make_agent(f"m={runs / kind}", env, SMALL_CEM, 7, cfg.precision)
        assert (agent.compute_dtype, agent.activation_dtype) == tuple(
            "float32" if d == "checkpoint" else d for d in dtypes)
        agent.reset(obs)
        acts[dtypes] = agent.act(obs, jax.random.key(1))[0]
    ref = acts[("checkpoint", "checkpoint")]
    for dtypes, a in acts.items():
        assert np.all(np.isfinite(a)) and a.shape == (2, 4)
        # same parameters, same keys: the low-precision plans stay near the float32 one
        assert np.abs(a - ref).max() < 0.5, dtypes
    with pytest.raises(ConfigError, match="activation_dtype"):  # bfloat16 activations need bfloat16 compute
        make_agent(f"m={runs / kind}", env, SMALL_CEM, 7, {"activation_dtype": "bfloat16"})


def test_tiny_live_eval_end_to_end(runs, tmp_path):
    cfg = eval_config(TINY, ["steps=4", "sets=[{name: main, episodes: 3, candidates: 6}]"])
    out = tmp_path / "eval"
    agents = ["random", "oracle", f"rssm={runs / 'rssm'}", f"tssm={runs / 'tssm'}"]
    logs: list[str] = []
    res = evaluate(cfg, agents, out, progress=False, log=logs.append)["main"]
    assert set(res) == {"random", "oracle", "rssm", "tssm"}
    evalset = json.loads((out / "evalset-main.json").read_text())
    assert len(evalset["keys"]) == 3 and evalset["initial_nc"] == sorted(evalset["initial_nc"])
    # every agent started from the same states
    recs = {n: np.load(out / "records" / "main" / f"{n}.npz") for n in res}
    for n in res:
        np.testing.assert_array_equal(recs[n]["nc"][:, 0], recs["random"]["nc"][:, 0])
        assert recs[n]["actions"].shape == (3, cfg.steps, 4) and recs[n]["nc"].shape == (3, cfg.steps + 1)
    assert recs["tssm"]["imagined"].shape == (3, cfg.steps, 64, 64, 3)
    assert recs["rssm"]["predicted_reward"].shape == (3, cfg.steps) and "predicted_reward" not in recs["oracle"]
    assert np.isfinite(recs["tssm"]["predicted_reward"]).all() and "predicted_flat" in res["tssm"]
    assert res["oracle"]["nc_final"] > res["random"]["nc_final"]
    for f in ("results.json", "results.csv", "results.md", "paired.json", "nc_per_step.png"):
        assert (out / f).stat().st_size > 0
    assert "| oracle |" in (out / "results.md").read_text()
    pairs = {(r["agent"], r["baseline"]): r for r in json.loads((out / "paired.json").read_text())["main"]}
    assert len(pairs) == 6  # every later agent against every earlier one
    gain = pairs["oracle", "random"]["nc_final"]
    assert np.isclose(gain["diff"], res["oracle"]["nc_final"] - res["random"]["nc_final"])
    assert gain["ci95"][0] <= gain["diff"] <= gain["ci95"][1]
    assert "| tssm − rssm |" in (out / "results.md").read_text()
    # videos: random is one panel wide, MPC agents show the imagined observation beside the real one
    v_random, v_tssm = read_mp4(out / "videos" / "random-main-ep0.mp4"), read_mp4(out / "videos" / "tssm-main-ep0.mp4")
    size = cfg.video.size
    assert v_random.shape[1:] == (size, size, 3) and v_tssm.shape[1:] == (size, 2 * size, 3)
    assert len(v_random) > cfg.video.fps * 1.5 + cfg.steps  # start and end stills plus frames of every action
    # the videos came from the eval's film of episode 0, which equals a replay of the record exactly (CPU) ...
    from planners import film, video as pvideo
    from planners.evalset import env_for, set_keys

    rec = dict(recs["tssm"])
    filmed = film.load(out / "records" / "main" / "tssm.film.npz", 0, rec["actions"], cfg.video.every)
    batch = env_for(cfg, 0, 3)
    replayed = pvideo.replay_poses(batch, evalset, rec, 0, cfg.video.every)
    assert len(filmed.steps) == cfg.steps and all(len(f) > 0 for f in filmed.steps)
    assert jax.tree.structure(filmed) == jax.tree.structure(replayed)
    for a, b in zip(jax.tree.leaves(filmed), jax.tree.leaves(replayed)):
        np.testing.assert_array_equal(a, b)
    other = rec["actions"].copy()
    other[0, -1] += 0.1
    assert film.load(out / "records" / "main" / "tssm.film.npz", 0, other, cfg.video.every) is None  # stale film
    assert film.load(out / "records" / "main" / "tssm.film.npz", 1, rec["actions"], cfg.video.every) is None
    # ... so rendering them again needs no re-simulation
    def no_replay(*a, **k):
        raise AssertionError("replayed although the episode was filmed")

    pvideo.replay_poses, keep = no_replay, pvideo.replay_poses
    try:
        pvideo.render_videos(cfg, out, ["tssm"], log=logs.append)
    finally:
        pvideo.replay_poses = keep
    # ... and filming did not change the run: the random agent unfilmed gives the same record
    from planners.evaluate import run_episodes

    key = jax.random.fold_in(jax.random.key(cfg.seed), 1000)
    plain = run_episodes(batch, make_agent("random", batch, cfg.cem, cfg.steps + 1), batch.reset(set_keys(evalset)),
                         cfg.steps, key, progress=False)
    np.testing.assert_array_equal(plain["nc"], recs["random"]["nc"])
    # a rerun reuses the records (nothing re-simulated) and gives the same table
    logs.clear()
    again = evaluate(cfg, agents, out, progress=False, videos=False, log=logs.append)["main"]
    assert sum("reusing" in m for m in logs) == 4
    assert again == res


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "configs" / "eval").glob("*.yaml")))
def test_shipped_configs_load(name):
    cfg = eval_config(ROOT / "configs" / "eval" / f"{name}.yaml")
    for s in cfg.sets:  # the simulator accepts the config's overrides for every set's garment
        env = simcloth.env_config(s.garment or cfg.garment, num_envs=1, **cfg.sim)
        assert simcloth.garments.make_garment(env.garment, env.garment_params).num_particles > 0


def test_cli_reports_bad_agent_and_config(tmp_path, capsys):
    assert cli.main(["eval", "--config", str(TINY), "--agent", "bogus", "--out", str(tmp_path)]) == 2
    assert "unknown agent" in capsys.readouterr().err
    assert cli.main(["eval", "--config", str(TINY), "--agent", "random", "--out", str(tmp_path),
                     "--set", "cem.populaton=3"]) == 2
    assert "cem.populaton" in capsys.readouterr().err


@pytest.fixture(scope="module")
def particle_dataset(tmp_path_factory):
    from datagen import cli as dcli

    out = tmp_path_factory.mktemp("ds") / "tiny"
    assert dcli.main(["run", "--config", str(ROOT / "configs" / "datagen" / "tiny.yaml"), "--out", str(out),
                      "--episodes", "2", "--set", "store_particles=true", "--set", "episode_steps=4"]) == 0
    return out


class _Recorded:
    """Plays back the dataset's own actions: replay must then reproduce the recorded outcomes."""

    name = "recorded"

    def __init__(self, actions):
        self.actions, self.t = actions, 0

    def reset(self, obs):
        pass

    def act(self, obs, key):
        a = self.actions[:, self.t]
        self.t += 1
        return a, {}


def test_replay_protocol(particle_dataset, runs, tmp_path, monkeypatch):
    from planners.replay import load_replay_data, replay_agent, replay_evaluate
    from simcloth import make_env

    ds, data = load_replay_data(particle_dataset, "train", None)
    cfg = ds.manifest["config"]
    env = make_env("towel", num_envs=len(data["seed"]), image_size=cfg["image_size"], **cfg["sim"])
    base = env.reset(jax.numpy.stack([jax.random.key(int(s)) for s in data["seed"]]))
    # the env reset from the episode seeds is the recorded episode's first state
    np.testing.assert_allclose(np.asarray(base.x), data["particles"][:, 0], atol=1e-5)
    again = replay_agent(env, base, _Recorded(data["action"]), data, jax.random.key(0), progress=False)
    # set_state starts the cloth at rest while the recording had residual velocities below the settle
    # threshold, and a grasp is a discontinuous event: most outcomes repeat, a few diverge
    err = np.abs(again - data["nc"][:, 1:])
    assert np.median(err) < 0.01 and (err < 0.03).mean() >= 0.6, err

    replay = lambda: replay_evaluate(eval_config(TINY, ["cem.population=32", "cem.iterations=2"]),  # noqa: E731
                                     ["random", "oracle", f"rssm={runs / 'rssm'}"], particle_dataset, tmp_path,
                                     split="all", progress=False, log=lambda *_: None)
    rows = replay()
    assert set(rows) == {"dataset actions", "random", "oracle", "rssm"}
    assert all(r["states"] == data["action"].size // 4 for r in rows.values())
    assert rows["oracle"]["delta"] > rows["random"]["delta"]
    saved = json.loads((tmp_path / "replay-all.json").read_text())
    assert saved["rows"]["rssm"] == rows["rssm"]
    # agents compared state by state: every later agent against every earlier one
    pairs = {(r["agent"], r["baseline"]): r["delta"] for r in saved["paired"]}
    assert set(pairs) == {("oracle", "random"), ("rssm", "random"), ("rssm", "oracle")}
    gain = pairs["oracle", "random"]
    assert np.isclose(gain["diff"], rows["oracle"]["delta"] - rows["random"]["delta"], atol=1e-6)
    assert gain["ci95"][0] <= gain["diff"] <= gain["ci95"][1]
    assert "| oracle − random |" in (tmp_path / "replay-all.md").read_text()
    # the same per tier of the NC the recorded states start from: the tiers partition the states
    by_tier = saved["by_tier"]
    assert sum(t["states"] for t in by_tier.values()) == rows["oracle"]["states"]
    assert np.isclose(sum(t["states"] * t["delta"]["oracle"] for t in by_tier.values()) / rows["oracle"]["states"],
                      rows["oracle"]["delta"], atol=1e-6)
    assert [(p["agent"], p["baseline"]) for p in next(iter(by_tier.values()))["paired"]] == list(pairs)
    assert "paired differences by tier" in (tmp_path / "replay-all.md").read_text()
    # every agent's record (for `planners compare`), reused by a rerun: nothing is replayed again
    rec = np.load(tmp_path / "records" / "replay-all" / "rssm.npz")
    assert rec["nc_after"].shape == rec["nc_before"].shape == data["action"].shape[:2]
    np.testing.assert_allclose((rec["nc_after"] - rec["nc_before"]).mean(), rows["rssm"]["delta"], atol=1e-6)

    def replayed_again(*args, **kw):
        raise AssertionError("a finished record was replayed again")

    monkeypatch.setattr("planners.replay.replay_agent", replayed_again)
    assert replay() == rows


def test_replay_needs_particles(tmp_path):
    from datagen import cli as dcli
    from planners.replay import load_replay_data

    out = tmp_path / "np"
    assert dcli.main(["run", "--config", str(ROOT / "configs" / "datagen" / "tiny.yaml"), "--out", str(out),
                      "--episodes", "1", "--set", "episode_steps=1"]) == 0
    with pytest.raises(ValueError, match="store_particles"):
        load_replay_data(out, "train", None)


def test_plan_precision_tool(particle_dataset, runs, capsys, monkeypatch):
    """tools/plan_precision.py: float32 planning reproduces the float32 reference exactly; the bfloat16 rows run on
    the same states."""
    import runpy

    monkeypatch.setattr("sys.argv", ["plan_precision.py", str(runs / "tssm"), str(particle_dataset), "--split",
                                     "all", "--episodes", "2", "--steps", "2", "--population", "32",
                                     "--iterations", "2"])
    runpy.run_path(str(ROOT / "tools" / "plan_precision.py"), run_name="__main__")
    rows = {r["precision"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
    assert list(rows) == ["float32", "bfloat16", "bfloat16-activations"]
    assert all(r["states"] == 4 and np.isfinite(r["float32_reward_of_choice"]) for r in rows.values())
    assert rows["float32"]["distance_to_float32_choice_median"] == 0.0
    assert rows["float32"]["reward_shortfall_median"] == 0.0
    assert rows["bfloat16-activations"]["activation_dtype"] == "bfloat16"
