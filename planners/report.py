"""Summaries of evaluation records (REFERENCE §2: final-step and max-so-far), and the files they go to."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from planners.config import tier_names
from simcloth.metrics import FLAT_NC

COLUMNS = [  # (key, header, format)
    ("episodes", "episodes", "{:d}"),
    ("nc_final", "NC final", "{:.3f}"),
    ("nc_final_se", "± s.e.", "{:.3f}"),
    ("nc_max", "NC max", "{:.3f}"),
    ("ni_final", "NI final", "{:.3f}"),
    ("ni_max", "NI max", "{:.3f}"),
    ("iou_final", "IoU final", "{:.3f}"),
    ("iou_max", "IoU max", "{:.3f}"),
    ("success_final", "success final", "{:.1%}"),
    ("success_any", "success any step", "{:.1%}"),
    ("steps_to_success", "steps to success", "{:.1f}"),
    ("plan_ms", "ms/action", "{:.1f}"),
]


def load_record(path: Path) -> dict:
    """An agent's record (``records/<set>/<agent>.npz``) as a dict of arrays."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def summarise(rec: dict, tiers: list[str] | None = None) -> dict:
    """Per-agent numbers from a record: means over episodes of the final and max-so-far values."""
    nc, ni, iou, ok = rec["nc"], rec["ni"], rec["iou"], rec["success"].astype(bool)
    after = ok[:, 1:]  # success reached by an action (observations 1..T)
    hit = after.any(1)
    first = np.where(hit, after.argmax(1) + 1, -1)
    out = {
        "episodes": int(nc.shape[0]),
        "nc_initial": float(nc[:, 0].mean()),
        "nc_final": float(nc[:, -1].mean()),
        "nc_final_se": float(nc[:, -1].std(ddof=1) / np.sqrt(len(nc))) if len(nc) > 1 else 0.0,
        "nc_max": float(nc.max(1).mean()),
        "ni_final": float(ni[:, -1].mean()),
        "ni_max": float(ni.max(1).mean()),
        "iou_final": float(iou[:, -1].mean()),
        "iou_max": float(iou.max(1).mean()),
        "success_final": float(ok[:, -1].mean()),
        "success_any": float(hit.mean()),
        "successes_final": int(ok[:, -1].sum()),
        "successes_any": int(hit.sum()),
        "steps_to_success": float(np.median(first[hit])) if hit.any() else None,  # None: never succeeded
        "plan_ms": float(np.median(rec["plan_ms"])),
    }
    out.update({k: None if np.isnan(v) else v for k, v in step_metrics(rec).items()})  # None: no such action
    if tiers is not None:
        t = np.asarray(tiers)
        out["nc_final_by_tier"] = {k: float(nc[t == k, -1].mean()) for k in dict.fromkeys(tiers)}
    return out


PAIRED_METRICS = {"nc_final": lambda rec: rec["nc"][:, -1], "nc_max": lambda rec: rec["nc"].max(1)}
# the replayed protocol's records (planners.replay): each episode's mean NC change over its recorded states
REPLAY_METRICS = {"delta": lambda rec: (rec["nc_after"] - rec["nc_before"]).mean(1)}


def _from_flat(rec: dict, of_flat: bool, values: np.ndarray) -> float:
    """Mean of the per-action ``values`` (E, T) of a live record over its actions taken from a flat state (NC
    above FLAT_NC) or from the others; NaN when there is none."""
    sel = (rec["nc"][:, :-1] > FLAT_NC) == of_flat
    return float(values[sel].mean()) if sel.any() else float("nan")


def _nc_change(rec: dict) -> np.ndarray:
    return rec["nc"][:, 1:] - rec["nc"][:, :-1]


# Per-run numbers of a live record that are not paired: each agent's actions start from the states its own earlier
# actions led to. They split an agent into flattening (from cloth not yet flat) and keeping (from flat cloth).
STEP_METRICS = {
    "flat_share": lambda rec: float((rec["nc"][:, :-1] > FLAT_NC).mean()),
    "delta_unflat": lambda rec: _from_flat(rec, False, _nc_change(rec)),
    "delta_flat": lambda rec: _from_flat(rec, True, _nc_change(rec)),
    "flat_lost": lambda rec: _from_flat(rec, True, rec["nc"][:, 1:] < FLAT_NC),
}
# An MPC agent's record also holds the reward its world model predicted for each action it chose (the first step
# of the plan). Beside the reward the simulator then gave, it separates a model that misjudges what its chosen
# actions do (predicted above realised: the planner exploits the model's errors) from one that foresees them.
PLAN_METRICS = {
    "predicted_unflat": lambda rec: _from_flat(rec, False, rec["predicted_reward"]),
    "realised_unflat": lambda rec: _from_flat(rec, False, rec["reward"][:, 1:]),
    "predicted_flat": lambda rec: _from_flat(rec, True, rec["predicted_reward"]),
    "realised_flat": lambda rec: _from_flat(rec, True, rec["reward"][:, 1:]),
}


def step_metrics(rec: dict) -> dict[str, float]:
    """STEP_METRICS of a live record, and PLAN_METRICS when it holds predicted rewards."""
    have = {**STEP_METRICS, **(PLAN_METRICS if "predicted_reward" in rec else {})}
    return {k: value(rec) for k, value in have.items()}


def state_tiers(nc_before: np.ndarray, tiers: tuple[float, ...]) -> dict[str, np.ndarray]:
    """Recorded states (E, T) grouped by the NC they start from: the eval config's initial-NC tiers (``tiers``:
    hard < tiers[0] <= medium < ...), and "flat" above the reward's FLAT_NC, where an action can at best keep what
    is there. Tier name -> (E, T) bool mask; empty tiers are left out."""
    names = tier_names(tiers) + ["flat"]
    idx = np.where(nc_before > FLAT_NC, len(tiers) + 1, np.searchsorted(np.asarray(tiers), nc_before, side="right"))
    return {n: idx == i for i, n in enumerate(names) if (idx == i).any()}


def tier_difference(d: np.ndarray, sel: np.ndarray, resamples: int = 10_000, seed: int = 0) -> dict:
    """Mean of a per-state difference ``d`` (runs, E, T) over the states ``sel`` (E, T) that every run shares:
    per run, pooled, and a 95 % interval from the crossed bootstrap of :func:`bootstrap_means` applied to each
    episode's sum over its selected states and to their count (the same resamples for both: a ratio estimate, so
    episodes weigh by how many of their states fall in the tier)."""
    sums = (d * sel).sum(-1)
    counts = np.broadcast_to(sel.sum(-1), sums.shape).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):  # a resample may hold none of the tier's states
        boot = bootstrap_means(sums, resamples, seed) / bootstrap_means(counts, resamples, seed)
    lo, hi = np.nanpercentile(boot, [2.5, 97.5])
    per_run = sums.sum(1) / sel.sum()
    return {"per_run": [float(x) for x in per_run], "diff": float(per_run.mean()), "ci95": [float(lo), float(hi)],
            "runs_higher": int((per_run > 0).sum())}


def replay_by_tier(deltas: dict[str, np.ndarray], nc_before: np.ndarray, tiers: tuple[float, ...],
                   resamples: int = 10_000, seed: int = 0, unpaired: tuple[str, ...] = ()) -> dict:
    """The replayed protocol per tier of the recorded states (:func:`state_tiers`): each agent's mean NC change
    over the tier's states, and every later-listed agent against every earlier one (:func:`tier_difference`)
    but those in ``unpaired``. ``deltas``: agent -> NC change (runs, E, T) from the same ``nc_before`` (E, T)."""
    names = [a for a in deltas if a not in unpaired]
    out = {}
    for tier, sel in state_tiers(nc_before, tiers).items():
        pairs = [{"agent": a, "baseline": b, **tier_difference(deltas[a] - deltas[b], sel, resamples, seed)}
                 for j, a in enumerate(names) for b in names[:j]]
        out[tier] = {"states": int(sel.sum()), "nc_before": float(nc_before[sel].mean()),
                     "delta": {a: float(d[:, sel].mean()) for a, d in deltas.items()}, "paired": pairs}
    return out


def replay_tier_markdown(by_tier: dict, title: str = "") -> list[str]:
    """Two tables of :func:`replay_by_tier`'s result: mean NC change per agent, and the paired differences."""
    if not by_tier:
        return []
    tiers = list(by_tier)
    agents = list(by_tier[tiers[0]]["delta"])
    head = " | ".join(f"{t}: {by_tier[t]['states']} states, mean NC {by_tier[t]['nc_before']:.2f}" for t in tiers)
    lines = [f"**{title}mean ΔNC by the NC the state starts from**", "", f"| agent | {head} |",
             "|---" * (1 + len(tiers)) + "|"]
    lines += [f"| {a} | " + " | ".join(f"{by_tier[t]['delta'][a]:+.3f}" for t in tiers) + " |" for a in agents]
    pairs = by_tier[tiers[0]]["paired"]
    if pairs:
        runs = len(pairs[0]["per_run"])
        higher = f", runs higher of {runs}" if runs > 1 else ""
        lines += ["", f"**{title}paired differences by tier** (pooled mean ΔNC, 95 % interval{higher})", "",
                  "| agent − baseline | " + " | ".join(tiers) + " |", "|---" * (1 + len(tiers)) + "|"]
        for i, p in enumerate(pairs):
            cells = []
            for t in tiers:
                r = by_tier[t]["paired"][i]
                cell = f"{r['diff']:+.3f} [{r['ci95'][0]:+.3f}, {r['ci95'][1]:+.3f}]"
                cells.append(cell + (f" {r['runs_higher']}/{runs}" if runs > 1 else ""))
            lines.append(f"| {p['agent']} − {p['baseline']} | " + " | ".join(cells) + " |")
    return lines


def bootstrap_means(d: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    """Bootstrap means of ``d`` (runs, episodes), resampling episodes and runs independently (crossed: every run
    holds the same episodes). With one run this is the plain episode bootstrap. The same ``seed`` draws the same
    episode resamples for every call with as many episodes."""
    rng = np.random.default_rng(seed)
    runs, eps = d.shape
    per_run = d[:, rng.integers(0, eps, (resamples, eps))].mean(-1)  # (runs, resamples)
    pick = rng.integers(0, runs, (resamples, runs))
    return np.take_along_axis(per_run.T, pick, axis=1).mean(1)


def paired(recs: dict[str, dict], resamples: int = 10_000, seed: int = 0, metrics=PAIRED_METRICS) -> list[dict]:
    """Every later-listed agent against every earlier one on the same initial states (episode i of both records
    starts from the same state): for each of ``metrics`` (name -> per-episode values of a record; default final
    and max-so-far NC) the mean per-episode difference (later - earlier), a percentile-bootstrap 95 % interval
    over episodes, and the share of episodes the later agent ends higher.
    Pairing removes the spread of the initial states, which unpaired standard errors would carry. Every pair uses
    the same resamples, so its interval does not depend on which other agents were evaluated."""
    names = list(recs)
    if len(names) < 2:
        return []
    rows = []
    for j, a in enumerate(names):
        for b in names[:j]:
            row = {"agent": a, "baseline": b}
            for key, value in metrics.items():
                d = value(recs[a]) - value(recs[b])
                lo, hi = np.percentile(bootstrap_means(d[None], resamples, seed), [2.5, 97.5])
                row[key] = {"diff": float(d.mean()), "ci95": [float(lo), float(hi)], "higher": float((d > 0).mean())}
            rows.append(row)
    return rows


def _paired_markdown(pairs: dict[str, list[dict]]) -> list[str]:
    lines = []
    for set_name, rows in pairs.items():
        if not rows:
            continue
        lines += [f"**{set_name}: paired differences** (same initial states; 95 % bootstrap intervals)", "",
                  "| agent − baseline | NC final | 95 % interval | ends higher | NC max | 95 % interval |",
                  "|---|---|---|---|---|---|"]
        for r in rows:
            f, m = r["nc_final"], r["nc_max"]
            lines.append(f"| {r['agent']} − {r['baseline']} | {f['diff']:+.3f} | [{f['ci95'][0]:+.3f}, "
                         f"{f['ci95'][1]:+.3f}] | {f['higher']:.0%} | {m['diff']:+.3f} | [{m['ci95'][0]:+.3f}, "
                         f"{m['ci95'][1]:+.3f}] |")
        lines.append("")
    return lines


def _fmt(fmt: str, v) -> str:
    return "–" if v is None else fmt.format(v)


def markdown(results: dict[str, dict], pairs: dict[str, list[dict]] | None = None) -> str:
    """The per-agent tables, then (given ``pairs`` from :func:`paired`) the paired differences."""
    lines = []
    for set_name, agents in results.items():
        lines += [f"**{set_name}**", "", "| agent | " + " | ".join(h for _, h, _ in COLUMNS) + " |",
                  "|---|" + "---|" * len(COLUMNS)]
        for name, row in agents.items():
            lines.append(f"| {name} | " + " | ".join(_fmt(f, row[k]) for k, _, f in COLUMNS) + " |")
        lines.append("")
    return "\n".join(lines + _paired_markdown(pairs or {}))


def plot(curves: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 3.6), squeeze=False)
    for ax, (set_name, agents) in zip(axes[0], curves.items()):
        for name, c in agents.items():
            ax.plot(np.arange(len(c)), c, marker=".", label=name)
        ax.set(title=f"{set_name}: mean NC per step", xlabel="actions taken", ylabel="NC", ylim=(0, 1.05))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(results: dict[str, dict], curves: dict[str, dict], out: Path, pairs: dict[str, list[dict]]) -> list[Path]:
    """results.json, results.csv, results.md (with the paired differences), paired.json and nc_per_step.png."""
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "results.json", out / "results.csv", out / "results.md", out / "paired.json",
             out / "nc_per_step.png"]
    files[0].write_text(json.dumps(results, indent=1))
    with files[1].open("w", newline="") as f:
        w = csv.writer(f)
        keys = [k for k, _, _ in COLUMNS] + ["nc_initial", "successes_final", "successes_any"]
        w.writerow(["set", "agent"] + keys)
        for set_name, agents in results.items():
            for name, row in agents.items():
                w.writerow([set_name, name] + ["" if row[k] is None else row[k] for k in keys])
    files[2].write_text(markdown(results, pairs))
    files[3].write_text(json.dumps(pairs, indent=1))
    plot(curves, files[4])
    return files
