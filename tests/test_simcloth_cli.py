"""`simcloth demo` writes a decodable H.264 video; `--help` works for every console script."""

import subprocess
import sys

import pytest

from simcloth import cli
from simcloth.video import read_mp4


def test_demo_writes_a_decodable_mp4(tmp_path):
    out = tmp_path / "demo.mp4"
    strip = tmp_path / "strip.png"
    rc = cli.main(["demo", "--garment", "towel", "--spacing", "0.04", "--size", "64", "--flatten-steps", "1",
                   "--every", "6", "--out", str(out), "--strip", str(strip)])
    assert rc == 0
    frames = read_mp4(out)
    assert frames.shape[1:] == (64, 64, 3)
    assert len(frames) > 20 + 10  # still frames at the start and the end plus the recorded actions
    assert frames.std() > 5  # not a blank video
    assert strip.stat().st_size > 1000


@pytest.mark.parametrize("prog", ["simcloth", "datagen", "worldmodel"])
def test_console_scripts_have_help(prog):
    r = subprocess.run([sys.executable, "-m", f"{prog}.cli", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "usage" in r.stdout.lower()
