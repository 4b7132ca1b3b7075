"""``planners compare``: paired differences across eval folders of the same eval set (e.g. training seeds)."""

import json

import numpy as np
import pytest

from planners import report
from planners.cli import main
from planners.compare import compare, markdown

EPISODES, STEPS = 12, 4


def _nc(seed, shift=0.0, steps=STEPS):
    rng = np.random.default_rng(seed)
    return np.clip(rng.uniform(0.3, 0.9, (EPISODES, steps + 1)) + shift, 0, 1).astype(np.float32)


def _eval_dir(path, records: dict, fingerprint="fp0", set_name="main"):
    """A folder laid out as `planners eval` writes it, with the given NC records."""
    (path / "records" / set_name).mkdir(parents=True)
    (path / f"evalset-{set_name}.json").write_text(json.dumps({"fingerprint": fingerprint}))
    for name, nc in records.items():
        np.savez(path / "records" / set_name / f"{name}.npz", nc=nc)
    (path / "results.json").write_text(json.dumps({set_name: {n: {} for n in records}}))
    return path


def test_pooled_difference_is_the_mean_of_the_runs_and_identical_runs_reduce_to_the_episode_bootstrap(tmp_path):
    base = _nc(0)
    runs = [_eval_dir(tmp_path / f"r{i}", {"rssm": base, "tssm": _nc(10 + i, shift)})
            for i, shift in enumerate([0.1, -0.05, 0.2])]
    out = compare(runs, resamples=2000)
    row = out["sets"]["main"]["paired"][0]
    assert (row["agent"], row["baseline"]) == ("tssm", "rssm")
    per_run = [float((_nc(10 + i, s)[:, -1] - base[:, -1]).mean()) for i, s in enumerate([0.1, -0.05, 0.2])]
    np.testing.assert_allclose(row["nc_final"]["per_run"], per_run, rtol=1e-6)
    np.testing.assert_allclose(row["nc_final"]["diff"], np.mean(per_run), rtol=1e-6)
    assert row["nc_final"]["runs_higher"] == sum(p > 0 for p in per_run)
    lo, hi = row["nc_final"]["ci95"]
    assert lo < row["nc_final"]["diff"] < hi
    np.testing.assert_allclose(out["sets"]["main"]["agents"]["tssm"]["nc_final"],
                               [_nc(10 + i, s)[:, -1].mean() for i, s in enumerate([0.1, -0.05, 0.2])], rtol=1e-6)

    # the same run twice: the run level adds nothing and the interval is report.paired's on that run
    same = [_eval_dir(tmp_path / f"s{i}", {"rssm": base, "tssm": _nc(10, 0.1)}) for i in range(2)]
    pooled = compare(same, resamples=2000)["sets"]["main"]["paired"][0]["nc_final"]
    one = report.paired({"rssm": {"nc": base}, "tssm": {"nc": _nc(10, 0.1)}}, resamples=2000)[0]["nc_final"]
    np.testing.assert_allclose(pooled["ci95"], one["ci95"], rtol=1e-6)

    # runs that disagree widen the pooled interval beyond that of either run
    split = [_eval_dir(tmp_path / f"d{i}", {"rssm": base, "tssm": np.clip(base + s, 0, 1)})
             for i, s in enumerate([0.15, -0.15])]
    wide = compare(split, resamples=2000)["sets"]["main"]["paired"][0]["nc_final"]
    assert wide["ci95"][0] < -0.1 and wide["ci95"][1] > 0.1 and wide["runs_higher"] == 1


def test_agent_selection_and_clear_errors(tmp_path):
    a = _eval_dir(tmp_path / "a", {"random": _nc(1), "rssm": _nc(2), "tssm": _nc(3)})
    b = _eval_dir(tmp_path / "b", {"rssm": _nc(4), "tssm": _nc(5)})
    for extra in ("random.film.npz", "random.tmp.npz"):  # a film and a save cut short are not records
        np.savez(b / "records" / "main" / extra, nc=_nc(8))
    out = compare([a, b], resamples=100)
    assert list(out["sets"]["main"]["agents"]) == ["rssm", "tssm"]  # only the agents both folders hold
    rows = compare([a, b], agents=["tssm", "rssm"], resamples=100)["sets"]["main"]["paired"]
    assert [(r["agent"], r["baseline"]) for r in rows] == [("rssm", "tssm")]
    with pytest.raises(ValueError, match="random"):
        compare([a, b], agents=["random", "rssm"])
    other = _eval_dir(tmp_path / "c", {"rssm": _nc(6), "tssm": _nc(7)}, fingerprint="fp1")
    with pytest.raises(ValueError, match="eval set 'main'.*differs"):
        compare([a, other])
    longer = _eval_dir(tmp_path / "e", {"rssm": _nc(6, steps=STEPS + 1), "tssm": _nc(7, steps=STEPS + 1)})
    with pytest.raises(ValueError, match="episodes x steps"):
        compare([a, longer])
    with pytest.raises(FileNotFoundError, match="planners eval"):
        compare([a, tmp_path])
    with pytest.raises(ValueError, match="at least two"):
        compare([a])


def test_cli_writes_the_tables(tmp_path, capsys):
    a = _eval_dir(tmp_path / "a", {"rssm": _nc(2), "tssm": _nc(3)})
    b = _eval_dir(tmp_path / "b", {"rssm": _nc(4), "tssm": _nc(5)})
    assert main(["compare", str(a), str(b), "--out", str(tmp_path / "cmp"), "--resamples", "200"]) == 0
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert "tssm − rssm" in md and md in capsys.readouterr().out
    assert json.loads((tmp_path / "cmp" / "compare.json").read_text())["runs"] == [str(a), str(b)]
    assert main(["compare", str(a), str(tmp_path), "--out", str(tmp_path / "bad")]) == 2
    assert "planners compare: error" in capsys.readouterr().err


def test_states_are_tiered_by_their_nc_and_tier_differences_are_state_means():
    nc = np.array([[0.2, 0.5, 0.7, 0.99], [0.98, 0.985, 0.45, 1.0]])
    tiers = report.state_tiers(nc, (0.45, 0.65))
    assert list(tiers) == ["hard", "medium", "easy", "flat"]  # flat: above the reward's FLAT_NC (0.98)
    assert [np.argwhere(m).tolist() for m in tiers.values()] == [[[0, 0]], [[0, 1], [1, 2]], [[0, 2], [1, 0]],
                                                                [[0, 3], [1, 1], [1, 3]]]
    assert list(report.state_tiers(np.full((2, 3), 0.5), (0.45, 0.65))) == ["medium"]  # empty tiers left out
    rng = np.random.default_rng(0)
    d = rng.normal(0.1, 0.05, (3, 20, 6))  # (runs, episodes, states)
    sel = rng.random((20, 6)) < 0.3
    r = report.tier_difference(d, sel, resamples=4000)
    np.testing.assert_allclose(r["per_run"], [x[sel].mean() for x in d])
    assert np.isclose(r["diff"], d[:, sel].mean()) and r["runs_higher"] == 3
    assert r["ci95"][0] < r["diff"] < r["ci95"][1] < 0.2
    # one run of equal differences: every resample's ratio is that difference
    flat = report.tier_difference(np.full((1, 20, 6), 0.1), sel)
    np.testing.assert_allclose(flat["ci95"], [0.1, 0.1])


def test_live_actions_split_into_flattening_and_keeping(tmp_path):
    nc = np.array([[0.5, 0.99, 0.99, 0.7, 1.0], [0.6, 0.8, 0.985, 0.95, 0.95]], np.float32)
    m = {k: f({"nc": nc}) for k, f in report.STEP_METRICS.items()}
    # from flat (NC > 0.98): 0.99 -> 0.99, 0.99 -> 0.7, 0.985 -> 0.95; from the others: the remaining five
    np.testing.assert_allclose(m["delta_flat"], (0.0 - 0.29 - 0.035) / 3, atol=1e-6)
    np.testing.assert_allclose([m["flat_lost"], m["flat_share"]], [2 / 3, 3 / 8])
    np.testing.assert_allclose(m["delta_unflat"], (0.49 + 0.3 + 0.2 + 0.185 + 0.0) / 5, atol=1e-6)
    assert np.isnan(report.STEP_METRICS["flat_lost"]({"nc": np.full((2, 3), 0.5)}))  # never flat
    runs = [_eval_dir(tmp_path / f"r{i}", {"rssm": nc, "tssm": np.roll(nc, i, axis=0)}) for i in range(2)]
    out = compare(runs, resamples=100)["sets"]["main"]
    assert out["agents"]["rssm"]["flat_lost"] == [m["flat_lost"]] * 2 and "flat_lost" not in out["paired"][0]
    assert "**main: flattening and keeping, per run**" in markdown(compare(runs, resamples=100))
    assert out["planned"] == {}  # no predicted rewards in these records


def test_predicted_rewards_are_set_beside_the_realised_ones(tmp_path):
    nc = np.array([[0.5, 0.99, 0.7], [0.99, 0.99, 0.6]], np.float32)
    pred = np.array([[0.4, 0.5], [0.3, 0.1]], np.float32)  # the model's reward for each chosen action
    reward = np.array([[0.0, 0.5, -0.5], [0.0, 0.5, -0.5]], np.float32)  # realised, one observation later
    m = {k: f({"nc": nc, "predicted_reward": pred, "reward": reward}) for k, f in report.PLAN_METRICS.items()}
    # from cloth not flat: only episode 0's first action; from flat: the other three
    np.testing.assert_allclose([m["predicted_unflat"], m["realised_unflat"]], [0.4, 0.5])
    np.testing.assert_allclose([m["predicted_flat"], m["realised_flat"]], [0.3, -1 / 6], atol=1e-6)
    runs = []
    for i in range(2):
        runs.append(_eval_dir(tmp_path / f"r{i}", {"random": nc, "rssm": nc}))
        np.savez(tmp_path / f"r{i}" / "records" / "main" / "rssm.npz", nc=nc, predicted_reward=pred + i,
                 reward=reward)
    planned = compare(runs, resamples=100)["sets"]["main"]["planned"]
    assert list(planned) == ["rssm"] and planned["rssm"]["predicted_unflat"] == pytest.approx([0.4, 1.4])
    assert "world model's reward for the actions it chose" in markdown(compare(runs, resamples=100))
    row = report.summarise({"nc": nc, "ni": nc, "iou": nc, "success": nc > 0.98, "plan_ms": np.ones(2),
                            "predicted_reward": pred, "reward": reward})
    assert row["realised_flat"] == pytest.approx(-1 / 6)
    z = np.zeros_like(nc)
    assert report.summarise({"nc": z, "ni": z, "iou": z, "success": z, "plan_ms": np.ones(2)})["delta_flat"] is None


def _replay(path, after: dict, before, split="all"):
    """Add `planners eval --replay` records (NC before and after each agent's one action) to a folder."""
    d = path / "records" / f"replay-{split}"
    d.mkdir(parents=True)
    for name, nc in after.items():
        np.savez(d / f"{name}.npz", nc_before=before, nc_after=nc)
    (path / f"replay-{split}.json").write_text(json.dumps({"rows": {"dataset actions": {}, **{n: {} for n in after}}}))
    return path


def test_replays_are_pooled_on_the_change_of_nc(tmp_path):
    before = _nc(0)[:, :-1]
    shifts = [0.05, -0.02, 0.1]
    runs = [_replay(_eval_dir(tmp_path / f"r{i}", {"rssm": _nc(1), "tssm": _nc(2)}),
                    {"random": _nc(3)[:, :-1], "rssm": before, "tssm": np.clip(before + s, 0, 1)}, before)
            for i, s in enumerate(shifts)]
    out = compare(runs, resamples=2000)
    assert set(out["sets"]) == {"main", "replay-all"}
    rep = out["sets"]["replay-all"]
    assert list(rep["agents"]) == ["random", "rssm", "tssm"]  # the order of replay-all.json's rows
    row = next(r for r in rep["paired"] if (r["agent"], r["baseline"]) == ("tssm", "rssm"))
    per_run = [float((np.clip(before + s, 0, 1) - before).mean()) for s in shifts]
    np.testing.assert_allclose(row["delta"]["per_run"], per_run, rtol=1e-5)
    np.testing.assert_allclose(row["delta"]["diff"], np.mean(per_run), rtol=1e-5)
    assert row["delta"]["runs_higher"] == 2 and "nc_final" not in row and "flat_lost" not in rep["agents"]["rssm"]
    np.testing.assert_allclose(rep["agents"]["rssm"]["delta"], [0, 0, 0], atol=1e-7)
    md = markdown(out)
    assert "**replay-all: paired differences over 3 runs**" in md and "replayed ΔNC, per run" in md
    # --agent: the live sets must hold them all; a replay compares those it holds
    sel = compare(runs, agents=["rssm", "tssm"], resamples=100)["sets"]["replay-all"]
    assert list(sel["agents"]) == ["rssm", "tssm"]
    # replays of other recorded states are not comparable
    other = _replay(_eval_dir(tmp_path / "o", {"rssm": _nc(1), "tssm": _nc(2)}),
                    {"rssm": before, "tssm": before}, np.clip(before + 0.01, 0, 1))
    with pytest.raises(ValueError, match="different recorded states"):
        compare([runs[0], other])
    # per tier of the NC before (the eval config's default tiers: the helper's JSON names none)
    tiers = rep["by_tier"]
    sel = (before >= 0.45) & (before < 0.65)
    assert tiers["medium"]["states"] == sel.sum() and "flat" not in tiers  # _nc never exceeds 0.9
    gain = next(p for p in tiers["medium"]["paired"] if (p["agent"], p["baseline"]) == ("tssm", "rssm"))
    per_run = [float((np.clip(before + s, 0, 1) - before)[sel].mean()) for s in shifts]
    np.testing.assert_allclose(gain["per_run"], per_run, rtol=1e-5)
    assert gain["runs_higher"] == 2 and "**replay-all: paired differences by tier**" in md
    # a folder holding only replays is comparable too
    only = [_replay(tmp_path / f"p{i}", {"rssm": before, "tssm": before}, before) for i in range(2)]
    assert list(compare(only, resamples=100)["sets"]) == ["replay-all"]
