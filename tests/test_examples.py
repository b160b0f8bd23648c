"""Every Python script under examples/ answers --help (exit 0, a usage line) without doing
any work, so a user can find out what it takes before running it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).parent.parent / "examples").glob("*.py"))


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_an_example_answers_help(script):
    done = subprocess.run([sys.executable, str(script), "--help"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "usage" in done.stdout.lower(), done.stdout


def test_ship_pretrained_names_what_is_missing(tmp_path):
    script = EXAMPLES[[p.name for p in EXAMPLES].index("ship_pretrained.py")]
    done = subprocess.run([sys.executable, str(script), str(tmp_path), "x"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 2
    assert "no complete vae, sf, set" in done.stderr
    assert not (tmp_path / "pretrained").exists()
