"""tools/train_ab.py: same-process A/B of training updates under different worldmodel.layers constants."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("train_ab", ROOT / "tools" / "train_ab.py")
train_ab = importlib.util.module_from_spec(spec)
spec.loader.exec_module(train_ab)


def test_variants_parse_and_bad_ones_are_named():
    assert train_ab.parse_variant("A:") == ("A", {})
    assert train_ab.parse_variant("B:CPU_FRAMES_PER_PIECE=5,PER_TAP_CHANNELS=32") == (
        "B", {"CPU_FRAMES_PER_PIECE": 5, "PER_TAP_CHANNELS": 32})
    with pytest.raises(SystemExit, match="not CONSTANT=VALUE"):
        train_ab.parse_variant("B:CPU_FRAMES_PER_PIECE")
    with pytest.raises(SystemExit, match="no constant 'NOPE'"):
        train_ab.main(["--model", "rssm-tiny", "A:", "B:NOPE=1"])


def test_tiny_ab_times_every_variant_and_restores_the_constants(capsys):
    from worldmodel import layers

    before = layers.CPU_FRAMES_PER_PIECE
    train_ab.main(["--model", "rssm-tiny", "--rounds", "3", "--batch", "2", "--seq", "12", "A:",
                   "B:CPU_FRAMES_PER_PIECE=4"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["variant"] for r in rows] == ["A", "B"] and all(len(r["s_all"]) == 3 for r in rows)
    assert rows[0]["first_loss"] == pytest.approx(rows[1]["first_loss"], rel=1e-5)  # pieces change no result
    assert layers.CPU_FRAMES_PER_PIECE == before
