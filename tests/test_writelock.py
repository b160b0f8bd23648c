"""One writer per partial directory (esc_cli.base.writelock): a second process that would
write the same artifact is refused in one line and touches nothing; the lock ends with its
process, however it ends, so the run resumes at once; within one process it is taken again;
a committed artifact carries no lock file; esc study leaves a run being written to its
writer."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from esc_cli.base.artifacts import EscError
from esc_cli.base.verify import verify_one
from esc_cli.base.writelock import LOCK_NAME, holder
from esc_cli.base.writer import ArtifactWriter
from esc_cli.cli import app
from esc_cli.runners.studyfile import load_study

CONFIG = {"what": "a lock test"}


def hold(out: Path, mark_id: str | None = None, cwd: Path | None = None) -> subprocess.Popen:
    """Another process that begins a writer at ``out`` (a "dataset" of CONFIG), writes a file
    into its partial directory, and waits; with ``mark_id``, it only takes the lock and
    writes that id as the partial's mark (a run's writer, as esc finetune would)."""
    script = textwrap.dedent(f"""
        import json, sys, time
        from pathlib import Path
        from esc_cli.base.artifacts import PARTIAL_MARK
        from esc_cli.base.writer import ArtifactWriter
        from esc_cli.base import writelock
        out, mark_id = Path({str(out)!r}), {mark_id!r}
        if mark_id is None:
            partial = ArtifactWriter("dataset", {CONFIG!r}, out=out).begin()
            (partial / "work.bin").write_bytes(b"half done")
        else:
            partial = out.parent / f".{{out.name}}.partial"
            writelock.acquire(partial)
            (partial / PARTIAL_MARK).write_text(json.dumps({{"id": mark_id, "kind": "run"}}))
        print("ready", flush=True)
        time.sleep(600)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            cwd=cwd)
    assert proc.stdout.readline().strip() == "ready"
    return proc


@pytest.fixture
def holding(tmp_path):
    procs = []

    def start(out: Path, mark_id: str | None = None) -> subprocess.Popen:
        procs.append(hold(out, mark_id, cwd=tmp_path))
        return procs[-1]

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()


def test_a_second_writer_is_refused_and_touches_nothing(tmp_path, holding):
    out = tmp_path / "ds"
    proc = holding(out)
    partial = tmp_path / ".ds.partial"
    before = sorted(p.name for p in partial.iterdir())
    with pytest.raises(EscError, match=rf"another esc process \(pid {proc.pid}\) is writing"):
        ArtifactWriter("dataset", CONFIG, out=out).begin()
    with pytest.raises(EscError, match="is writing"):  # another id, or --force: still refused
        ArtifactWriter("dataset", {"what": "else"}, out=out, force=True).begin()
    assert sorted(p.name for p in partial.iterdir()) == before
    assert (partial / "work.bin").read_bytes() == b"half done"
    assert holder(partial) == proc.pid


def test_the_lock_ends_with_its_process_so_the_run_resumes(tmp_path, holding):
    out = tmp_path / "ds"
    proc = holding(out)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = tmp_path / ".ds.partial"
    assert holder(partial) is None
    writer = ArtifactWriter("dataset", CONFIG, out=out)
    assert writer.begin() == partial and (partial / "work.bin").is_file()  # resumed, not wiped
    assert holder(partial) == os.getpid()
    writer.commit()
    assert not (out / LOCK_NAME).exists() and verify_one(out).ok
    assert holder(partial) is None


def test_one_process_takes_its_own_lock_again(tmp_path):
    out = tmp_path / "ds"
    first = ArtifactWriter("dataset", CONFIG, out=out)
    (first.begin() / "work.bin").write_bytes(b"x")
    second = ArtifactWriter("dataset", CONFIG, out=out)  # the same stage, resumed in-process
    assert (second.begin() / "work.bin").is_file()
    second.abandon()
    assert not (tmp_path / ".ds.partial").exists()


def test_finetune_into_a_partial_being_written_is_one_line_exit_2(tmp_path, holding):
    out = tmp_path / "run"
    holding(out, mark_id="0" * 64)
    partial = tmp_path / ".run.partial"
    before = {p.name: p.read_bytes() for p in partial.iterdir()}
    done = CliRunner().invoke(app, ["finetune", "--task", "goal", "--method", "random",
                                    "--seeds", "1", "--steps", "200", "--eval-every", "100",
                                    "--eval-episodes", "1", "--out", str(out)],
                              env={"COLUMNS": "300"})
    assert done.exit_code == 2, done.output
    lines = [line for line in done.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "another esc process" in lines[0] and "Traceback" not in lines[0]
    assert {p.name: p.read_bytes() for p in partial.iterdir()} == before and not out.exists()


def test_study_leaves_a_run_being_written_to_its_writer(tmp_path, holding, monkeypatch):
    file = tmp_path / "locked.toml"
    file.write_text(textwrap.dedent("""
        name = "locked"
        dir = "kept"
        seeds = 1
        steps = 200
        eval_every = 100
        eval_episodes = 1
        [tasks.goal]
        [tasks.pickup-grey-box]
        [arms.random]
        method = "random"
    """))
    cell = next(c for c in load_study(file).select(None) if c.task == "goal")
    proc = holding(cell.work, mark_id=cell.id)
    monkeypatch.chdir(tmp_path)  # the study's work directory is relative to where it runs

    def study(*args: str) -> str:
        result = CliRunner().invoke(app, ["study", *args, str(file)], env={"COLUMNS": "200"})
        assert result.exit_code == 0, result.output
        return result.output

    runs = json.loads(study("status", "--json"))["runs"]
    assert {r["task"]: (r["state"], r["writer"]) for r in runs} == {
        "goal": ("partial", proc.pid), "pickup-grey-box": ("missing", None)}
    assert f"goal/random (pid {proc.pid})" in " ".join(study("run").split())
    runs = json.loads(study("status", "--json"))["runs"]
    assert {r["task"]: r["state"] for r in runs} == {"goal": "partial",
                                                      "pickup-grey-box": "complete"}
