"""World-model training: overfitting, the non-finite guard, checkpoints, resume, datagen datasets, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from worldmodel import checkpoint as ckpt
from worldmodel import cli
from worldmodel import data as wdata
from worldmodel import parallel
from worldmodel.config import ConfigError, load_config
from worldmodel.synthetic import episodes as synthetic
from worldmodel.train import TrainingError, init_state, make_step, step_key, train

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "worldmodel"
EPISODES = synthetic(n=3, T=5, size=64, seed=0)


def _cfg(name, *overrides):
    return load_config(CONFIGS / f"{name}.yaml", list(overrides))


OVERFIT = ("data.augment=false", "optim.lr=3.0e-3")


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


@pytest.mark.parametrize("name", ["rssm-tiny", "tssm-tiny"])
def test_overfits_one_batch(name):
    cfg = _cfg(name, *OVERFIT)
    graphdef, tx, state = init_state(cfg)
    update, _ = make_step(graphdef, tx, cfg, parallel.make_mesh())
    steps = wdata.to_steps(EPISODES, cfg.model.image)
    window = wdata.gather_windows(steps, np.array([0, 7]), cfg.data.seq_len)
    history = []
    for i in range(60):
        state, m = update(state, window, step_key(0, i))
        history.append(jax.device_get(m))
    first, last = history[0], history[-1]
    assert last["image_mse"] < 0.4 * first["image_mse"]
    assert last["reward_mse"] < 0.5 * first["reward_mse"]
    assert last["loss"] < first["loss"]
    assert all(h["finite"] for h in history)


def test_nonfinite_update_is_skipped_and_counted():
    cfg = _cfg("rssm-tiny", *OVERFIT)
    graphdef, tx, state = init_state(cfg)
    update, _ = make_step(graphdef, tx, cfg, parallel.make_mesh())
    steps = wdata.to_steps(EPISODES, cfg.model.image)
    window = wdata.gather_windows(steps, np.array([0, 3]), cfg.data.seq_len)
    before = jax.device_get(state.params)
    bad = dict(window, rewards=window["rewards"].copy())
    bad["rewards"][0, 2] = np.nan
    state, m = update(state, bad, step_key(0, 0))
    assert not bool(m["finite"]) and int(state.skipped) == 1 and int(state.streak) == 1
    assert _leaves_equal(before, jax.device_get(state.params))
    state, m = update(state, window, step_key(0, 1))
    assert bool(m["finite"]) and int(state.streak) == 0 and int(state.skipped) == 1
    assert not _leaves_equal(before, jax.device_get(state.params))


def test_training_stops_after_too_many_nonfinite(tmp_path):
    cfg = _cfg("rssm-tiny", "train.max_nonfinite=3", "train.ckpt_every=100", "data.seq_len=4")
    eps = dict(EPISODES, reward=np.full_like(EPISODES["reward"], np.nan))
    with pytest.raises(TrainingError, match="non-finite"):
        train(cfg, eps, tmp_path / "run", steps=8, progress=False)
    assert ckpt.manager(tmp_path / "run").latest_step() is None  # no checkpoint of a broken run


def test_checkpoint_refuses_nan(tmp_path):
    cfg = _cfg("rssm-tiny")
    _, _, state = init_state(cfg)
    tree = jax.tree.map(lambda x: x, state.as_dict())
    bias = tree["params"]["reward_head"]["layers"][0]["bias"]
    bias[...] = jnp.full_like(bias[...], jnp.nan)
    with pytest.raises(ckpt.CheckpointError, match="NaN"):
        ckpt.save(ckpt.manager(tmp_path), 1, tree, cfg)


def test_resume_is_bit_identical_and_checkpoint_rebuilds_model(tmp_path):
    cfg = _cfg("tssm-tiny", "train.ckpt_every=3", "train.log_every=1")
    full = train(cfg, EPISODES, tmp_path / "full", steps=6, progress=False)
    train(cfg, EPISODES, tmp_path / "cut", steps=3, progress=False)  # "interrupted" after 3 updates
    resumed = train(cfg, EPISODES, tmp_path / "cut", steps=6, progress=False)
    assert _leaves_equal(jax.device_get(full.params), jax.device_get(resumed.params))
    assert _leaves_equal(jax.device_get(full.opt_state), jax.device_get(resumed.opt_state))
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]

    # save/restore round trip of the whole train state is bit-identical
    mgr = ckpt.manager(tmp_path / "full")
    _, restored = ckpt.restore(mgr, jax.device_get(full.as_dict()))
    assert _leaves_equal(restored, jax.device_get(full.as_dict()))

    # the checkpoint alone rebuilds the model (config read from the checkpoint)
    model, saved_cfg, step = ckpt.load_model(tmp_path / "full")
    assert step == 6 and saved_cfg.model == cfg.model
    assert _leaves_equal(nnx.state(model, nnx.Param), jax.device_get(full.params))
    model3, _, step3 = ckpt.load_model(tmp_path / "full" / "checkpoints" / "3")
    assert step3 == 3


def test_resume_with_other_model_config_is_refused(tmp_path):
    cfg = _cfg("rssm-tiny", "train.ckpt_every=2", "data.seq_len=4")
    train(cfg, EPISODES, tmp_path / "run", steps=2, progress=False)
    with pytest.raises(TrainingError, match="'model'"):
        train(_cfg("rssm-tiny", "train.ckpt_every=2", "model.rssm.deter=8"), EPISODES, tmp_path / "run",
              steps=4, progress=False)


def test_host_streamed_data_trains(tmp_path):
    cfg = _cfg("rssm-tiny", "data.in_memory=never", "train.ckpt_every=2", *OVERFIT)
    state = train(cfg, EPISODES, tmp_path / "run", steps=2, progress=False)
    assert int(state.step) == 2 and int(state.skipped) == 0


def _datagen_dataset(path, episodes=4):
    """A small datagen dataset (64 px, T = 5, two episodes per segment) from the seeded fake producer."""
    runner = pytest.importorskip("datagen.runner")
    from clothwm.config import from_dict
    from datagen.config import DatagenConfig

    try:
        from tests.test_datagen_store import fake_producer
    except ImportError:
        pytest.skip("datagen's fake producer is not importable")
    dcfg = from_dict(DatagenConfig, {"seed": 3, "episodes": episodes, "episodes_per_segment": 2,
                                     "episode_steps": 4, "image_size": 64})
    runner.generate(dcfg, path, producer=fake_producer, progress=False)
    return path


def test_lazy_stream_trains_like_host_memory_and_resumes(tmp_path, monkeypatch):
    """Windows read lazily from zarr give the parameters of host sampling from memory, across a resume."""
    path = _datagen_dataset(tmp_path / "ds", episodes=5)
    image = _cfg("rssm-tiny").model.image
    base = ("train.ckpt_every=2", *OVERFIT)
    memory = train(_cfg("rssm-tiny", *base, "data.in_memory=never", "data.stream=memory"),
                   wdata.LazySteps(path, "train", image), tmp_path / "memory", steps=4, progress=False)

    def whole_split(*args, **kwargs):
        raise AssertionError("the lazy path loaded the whole split")

    monkeypatch.setattr(wdata, "load_dataset", whole_split)
    monkeypatch.setattr(wdata.LazySteps, "load", whole_split)
    # 'auto' streams lazily when the split exceeds host_fraction of host memory; the resume may change data.stream
    train(_cfg("rssm-tiny", *base, "data.host_fraction=1.0e-12"), wdata.LazySteps(path, "train", image),
          tmp_path / "lazy", steps=2, progress=False)
    lazy = train(_cfg("rssm-tiny", *base, "data.stream=lazy"), wdata.LazySteps(path, "train", image),
                 tmp_path / "lazy", steps=4, progress=False)
    assert _leaves_equal(jax.device_get(memory.params), jax.device_get(lazy.params))
    assert _leaves_equal(jax.device_get(memory.opt_state), jax.device_get(lazy.opt_state))


def test_bad_stream_config_names_the_key():
    with pytest.raises(ConfigError, match=r"^data\.stream: 'disk' is not one of"):
        _cfg("rssm-tiny", "data.stream=disk")
    with pytest.raises(ConfigError, match=r"^data\.stream: 'lazy' cannot be combined with in_memory: always"):
        _cfg("rssm-tiny", "data.stream=lazy", "data.in_memory=always")
    with pytest.raises(ConfigError, match=r"^data\.host_fraction"):
        _cfg("rssm-tiny", "data.host_fraction=0")


def test_train_cli_on_a_datagen_dataset(tmp_path, capsys):
    store = pytest.importorskip("datagen.store")
    _datagen_dataset(tmp_path / "ds")
    ds = store.open_dataset(tmp_path / "ds")
    assert ds.num_episodes == 4
    code = cli.main(["train", "--config", str(CONFIGS / "rssm-tiny.yaml"), "--data", str(tmp_path / "ds"),
                     "--out", str(tmp_path / "run"), "--steps", "2", "--quiet", "--set", "train.ckpt_every=2",
                     "--set", "data.seq_len=4"])
    assert code == 0, capsys.readouterr().err
    model, _, step = ckpt.load_model(tmp_path / "run")
    assert step == 2
    # the reader's alignment (docs/dataset.md): rgb[t,0,0,0] = t, action[t,0] = t/100, reward[t] = (t+1)/100
    eps = wdata.load_dataset(tmp_path / "ds", "train", load_config(CONFIGS / "rssm-tiny.yaml").model.image)
    steps = wdata.to_steps(eps, load_config(CONFIGS / "rssm-tiny.yaml").model.image)
    t = steps["rgb"][:, 0, 0, 0].astype(int)
    later = ~steps["is_first"]
    np.testing.assert_allclose(steps["actions"][later, 0] * 100, t[later] - 1, atol=1e-4)
    np.testing.assert_allclose(steps["rewards"][later] * 100, t[later], atol=1e-4)


def test_train_cli_reports_missing_data(tmp_path, capsys):
    code = cli.main(["train", "--config", str(CONFIGS / "rssm-tiny.yaml"), "--data", str(tmp_path / "nope"),
                     "--out", str(tmp_path / "run"), "--quiet"])
    assert code == 2
    assert "error" in capsys.readouterr().err
