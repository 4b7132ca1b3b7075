"""Result summaries: paired differences between agents on the same initial states."""

import numpy as np

from planners import report


def test_paired_differences_and_intervals():
    rng = np.random.default_rng(0)
    start = rng.uniform(0.3, 0.7, (40, 1))  # the shared initial states, widely spread
    base = np.concatenate([start, start + 0.1], 1)
    recs = {"rssm": {"nc": base}, "tssm": {"nc": base + [0.0, 0.05]},
            "mixed": {"nc": base + [[0, 0.05], [0, -0.05]] * 20}}
    rows = {(r["agent"], r["baseline"]): r for r in report.paired(recs)}
    assert set(rows) == {("tssm", "rssm"), ("mixed", "rssm"), ("mixed", "tssm")}  # later minus earlier
    better = rows["tssm", "rssm"]["nc_final"]
    # a constant per-episode gain: the interval collapses onto it even though the states spread by 0.4
    assert np.allclose([better["diff"], *better["ci95"]], 0.05) and better["higher"] == 1.0
    mixed = rows["mixed", "rssm"]["nc_final"]  # +0.05 and -0.05 alternating: mean 0, interval spans 0
    assert abs(mixed["diff"]) < 1e-12 and mixed["ci95"][0] < 0 < mixed["ci95"][1] and mixed["higher"] == 0.5
    assert rows["mixed", "tssm"]["nc_final"]["diff"] < 0
    assert np.isclose(rows["tssm", "rssm"]["nc_max"]["diff"], 0.05)  # max-so-far: the last step here
    assert report.paired(recs) == report.paired(recs)  # seeded bootstrap
    # a pair's interval does not depend on the other agents evaluated alongside
    noisy = {"nc": base + rng.normal(0.0, 0.05, base.shape)}
    among = {(r["agent"], r["baseline"]): r for r in report.paired({**recs, "noisy": noisy})}
    assert report.paired({"rssm": recs["rssm"], "noisy": noisy}) == [among["noisy", "rssm"]]
    text = report.markdown({"main": {}}, {"main": report.paired(recs)})
    assert "| tssm − rssm | +0.050 | [+0.050, +0.050] | 100% |" in text


def test_summary_standard_error():
    row = report.summarise({"nc": np.array([[0.5, 0.6], [0.5, 0.8]]), "ni": np.zeros((2, 2)),
                            "iou": np.zeros((2, 2)), "success": np.zeros((2, 2)), "plan_ms": np.ones(1)})
    assert np.isclose(row["nc_final"], 0.7) and np.isclose(row["nc_final_se"], 0.1)
