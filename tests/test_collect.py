"""esc collect: the dataset layout, determinism, atomicity, resume, bad input, the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from esc_cli.base.artifacts import open_artifact
from esc_cli.cli import app
from esc_cli.pretrain import collect as collect_module
from esc_cli.pretrain.collect import ARRAYS, CollectConfig, collect

runner = CliRunner()
SMALL = CollectConfig(domains=3, samples_per_domain=500, episode_length=40, seed=7)


def arrays(artifact):
    group = zarr.open_group(str(artifact.path / "data.zarr"), mode="r")
    return {name: group[name][:] for name in ARRAYS}


def test_dataset_layout(tiny_dataset):
    group = zarr.open_group(str(tiny_dataset.path / "data.zarr"), mode="r")
    n = 3 * 700
    assert group["obs"].shape == group["next_obs"].shape == (n, 7, 7, 3)
    assert group["obs"].dtype == np.uint8 and group["action"].dtype == np.uint8
    assert group["domain"].dtype == np.int16
    data = {name: group[name][:] for name in ARRAYS}
    assert set(np.unique(data["action"])) <= set(range(6))
    assert np.array_equal(data["domain"], np.repeat(np.arange(3), 700))  # domain order
    assert data["step"].max() == 49 and not data["terminated"].any()
    assert np.array_equal(data["truncated"], data["step"] == 49)
    # episode order inside a domain, and x' of one step is x of the next within an episode
    same_episode = data["step"][1:] > 0
    assert np.array_equal(data["obs"][1:][same_episode], data["next_obs"][:-1][same_episode])
    manifest = tiny_dataset.manifest
    assert manifest["kind"] == "dataset" and len(manifest["domains"]) == 3
    assert {"layout", "rooms", "placement"} <= set(manifest["domains"][0])
    assert manifest["metrics"]["samples_per_s"] > 0
    assert manifest["metrics"]["bytes_per_sample"] < 2 * 147  # compressed
    assert manifest["shapes"]["obs"] == [n, 7, 7, 3]


def test_same_seed_same_id_and_bytes_whatever_workers(tmp_path):
    one, _ = collect(SMALL, workers=1, out=tmp_path / "w1", quiet=True)
    two, _ = collect(SMALL, workers=2, out=tmp_path / "w2", quiet=True)
    assert one.id == two.id
    a, b = arrays(one), arrays(two)
    assert all(np.array_equal(a[k], b[k]) for k in ARRAYS)
    other, _ = collect(CollectConfig(**{**SMALL.__dict__, "seed": 8}), out=tmp_path / "s8",
                       quiet=True)
    assert other.id != one.id and not np.array_equal(arrays(other)["obs"], a["obs"])


def test_same_command_again_skips_and_force_redoes(tmp_path):
    first, skipped = collect(SMALL, out=tmp_path / "d", quiet=True)
    assert not skipped
    again, skipped = collect(SMALL, out=tmp_path / "d", quiet=True)
    assert skipped and again.id == first.id
    redone, skipped = collect(SMALL, out=tmp_path / "d", force=True, quiet=True)
    assert not skipped and redone.id == first.id


def test_interrupt_leaves_nothing_complete_and_rerun_resumes(tmp_path, monkeypatch):
    out = tmp_path / "d"
    real_write_done = collect_module._write_done

    def interrupt_after_first_domain(partial, done):
        real_write_done(partial, done)
        raise KeyboardInterrupt

    monkeypatch.setattr(collect_module, "_write_done", interrupt_after_first_domain)
    with pytest.raises(KeyboardInterrupt):
        collect(SMALL, out=out, quiet=True)
    assert not out.exists()  # nothing that looks complete
    monkeypatch.setattr(collect_module, "_write_done", real_write_done)
    resumed, _ = collect(SMALL, out=out, quiet=True)
    assert resumed.metrics["domains_resumed"] == 1
    fresh, _ = collect(SMALL, out=tmp_path / "fresh", quiet=True)
    a, b = arrays(resumed), arrays(fresh)
    assert all(np.array_equal(a[k], b[k]) for k in ARRAYS)


def test_killed_process_leaves_no_artifact_and_the_same_command_resumes(tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "esc_cli", "collect", "--domains", "4",
           "--samples-per-domain", "20000", "--workers", "1", "--out", str(out), "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    done_file = tmp_path / ".killed.partial" / collect_module.DONE_FILE
    deadline = time.time() + 120
    while not done_file.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists()
    result = subprocess.run(cmd, capture_output=True, text=True, check=True)
    manifest = json.loads(result.stdout)
    assert manifest["metrics"]["domains_resumed"] >= 1
    assert open_artifact(out, kind="dataset").id == manifest["id"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--domains", "0"], "--domains 0"),
        (["--domains", "151"], "--domains 151"),
        (["--samples-per-domain", "-5"], "--samples-per-domain -5"),
        (["--episode-length", "0"], "--episode-length 0"),
        (["--workers", "-1"], "--workers -1"),
    ],
)
def test_bad_sizes_one_line_nonzero_nothing_written(tmp_path, args, message):
    out = tmp_path / "never"
    # small defaults first: a later option overrides an earlier one
    result = runner.invoke(app, ["collect", "--samples-per-domain", "10", *args, "--out", str(out)])
    assert result.exit_code != 0
    assert message in result.output and "Traceback" not in result.output
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_out_holding_another_artifact_is_refused(tmp_path, tiny_dataset):
    result = runner.invoke(app, ["collect", "--domains", "1", "--samples-per-domain", "10",
                                 "--out", str(tiny_dataset.path)])
    assert result.exit_code == 2
    assert "already holds a dataset artifact" in result.output
    assert open_artifact(tiny_dataset.path).id == tiny_dataset.id  # untouched


def test_out_holding_other_files_is_refused(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    result = runner.invoke(app, ["collect", "--domains", "1", "--samples-per-domain", "10",
                                 "--out", str(tmp_path / "mine")])
    assert result.exit_code == 2 and "not an artifact" in result.output
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["notes.txt"]


def test_unwritable_out_is_refused(tmp_path):
    (tmp_path / "afile").write_text("")
    result = runner.invoke(app, ["collect", "--domains", "1", "--samples-per-domain", "10",
                                 "--out", str(tmp_path / "afile" / "data")])
    assert result.exit_code == 2 and "is a file" in result.output
    assert "Traceback" not in result.output


def test_cli_collect_and_info(tmp_path):
    out = tmp_path / "d"
    result = runner.invoke(app, ["collect", "--domains", "2", "--samples-per-domain", "100",
                                 "--episode-length", "10", "--workers", "2", "--out", str(out),
                                 "--json"])
    assert result.exit_code == 0, result.output
    info = runner.invoke(app, ["info", str(out), "--json"])
    manifest = json.loads(info.stdout)
    assert manifest["kind"] == "dataset" and manifest["config"]["domains"] == 2
    assert runner.invoke(app, ["info", str(out)]).exit_code == 0
    missing = runner.invoke(app, ["info", str(tmp_path / "nope")])
    assert missing.exit_code == 2 and "no such directory" in missing.output


def test_help_lists_every_stage():
    result = runner.invoke(app, ["--help"])
    for stage in ("collect", "train-vae", "train-sf", "build-set", "finetune", "eval",
                  "pipeline", "info"):
        assert stage in result.output
