"""The quickstart's smoke run (every stage of the pipeline), its reuse on a rerun, and README <-> CI agreement."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from clothwm import cli
from clothwm.quickstart import load_config, run

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quickstart_smoke_runs_every_stage_and_reuses_on_rerun(tmp_path):
    cfg = load_config("configs/quickstart/smoke.yaml")
    out = tmp_path / "qs"
    logs: list[str] = []
    results = run(cfg, out, log=logs.append)
    assert set(results["main"]) == {"random", "oracle", "rssm", "tssm"}
    for f in ("offline/tables.md", "offline/rollout.png", "eval/results.md", "eval/nc_per_step.png",
              "eval/videos/tssm-main-ep0.mp4", "rssm/metrics.jsonl", "data/manifest.json"):
        assert (out / f).stat().st_size > 0, f
    assert "Table 5.3" in (out / "offline" / "tables.md").read_text()
    text = "\n".join(logs)
    assert str(out / "eval" / "results.md") in text  # the user is told where things are
    mtimes = {p: p.stat().st_mtime for p in out.rglob("*.mp4")}
    logs.clear()
    again = run(cfg, out, log=logs.append)
    assert again == results
    text = "\n".join(logs)
    assert text.count("reusing") >= 5  # offline tables and all four agent records
    assert all(p.stat().st_mtime == t for p, t in mtimes.items())  # videos kept


def test_quickstart_bad_config_is_a_clear_error(capsys):
    assert cli.main(["quickstart", "--set", "modles.rssm.steps=3"]) == 2
    assert "modles" in capsys.readouterr().err


def _readme_commands():
    text = (ROOT / "README.md").read_text()
    out = {}
    for tag in ("install", "test"):
        m = re.search(rf"<!-- ci:{tag} -->\s*```(?:bash)?\n(.+?)\n```", text, re.S)
        assert m, f"README lacks the ci:{tag} block"
        out[tag] = m.group(1).strip()
    return out


def test_readme_commands_are_what_ci_runs():
    cmds = _readme_commands()
    assert "clothwm quickstart" in cmds["install"] and 'pip install -e ".[test]"' in cmds["install"]
    assert cmds["test"].split("&&")[-1].split()[0] == "pytest"
    # .ci/run extracts exactly these lines (the same awk program it uses)
    for tag, want in cmds.items():
        got = subprocess.run(["bash", "-c", f"source <(sed -n '/^readme_command()/,/^}}/p' .ci/run); "
                              f"readme_command ci:{tag}"],
                             cwd=ROOT, capture_output=True, text=True)
        assert got.returncode == 0, got.stderr
        assert got.stdout.strip() == want
