"""Every Python script under examples/ answers --help (exit 0, a usage line) without doing
any work, so a user can find out what it takes before running it; run in-process as
``python SCRIPT --help`` would run it (``runpy``, ``__main__``)."""

from __future__ import annotations

import runpy
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).parent.parent / "examples").glob("*.py"))


def run_script(script: Path, *args: str) -> int:
    """Run ``script`` as ``__main__`` with ``args``; its exit code (0 if it returns)."""
    argv = sys.argv
    sys.argv = [str(script), *args]
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as end:
        return end.code if isinstance(end.code, int) else (0 if end.code is None else 1)
    finally:
        sys.argv = argv
    return 0


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_an_example_answers_help(script, capsys):
    assert run_script(script, "--help") == 0
    assert "usage" in capsys.readouterr().out.lower()


def test_ship_pretrained_names_what_is_missing(tmp_path):
    script = EXAMPLES[[p.name for p in EXAMPLES].index("ship_pretrained.py")]
    done = subprocess.run([sys.executable, str(script), str(tmp_path), "x"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 2
    assert "no complete vae, sf, set" in done.stderr
    assert not (tmp_path / "pretrained").exists()


def test_ship_pretrained_refuses_an_input_outside_the_checkout(tmp_path):
    from esc_cli.base.writer import ArtifactWriter

    script = EXAMPLES[[p.name for p in EXAMPLES].index("ship_pretrained.py")]
    made = {}
    for kind, out, inputs in (("dataset", tmp_path / "disk" / "dataset", {}),
                              ("vae", tmp_path / "checkout" / "pretrained" / "x" / "vae",
                               {"dataset": "dataset"})):
        writer = ArtifactWriter(kind, {"x": 1}, out=out,
                                inputs={k: made[v] for k, v in inputs.items()})
        writer.begin()
        made[kind] = writer.commit()
    before = (made["vae"].path / "manifest.json").read_text()
    done = subprocess.run([sys.executable, str(script), "--in-place", "pretrained/x/vae"],
                          capture_output=True, text=True, cwd=tmp_path / "checkout")
    assert done.returncode == 1
    assert "dataset's relative path ../../../../disk/dataset leaves" in done.stderr
    assert (made["vae"].path / "manifest.json").read_text() == before  # nothing half-written
