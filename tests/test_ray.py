"""--backend ray on a real local Ray instance (ray.init(num_cpus=2)): collect byte-identical
to local, finetune's seed groups merged into the local run, a killed worker retried from its
checkpoint, and bad input refused before Ray starts."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from esc_cli.base import raysession
from esc_cli.base.device import torch_threads
from esc_cli.base.stage import CHECKPOINT
from esc_cli.cli import app
from esc_cli.downstream import finetune as ft
from esc_cli.pretrain.collect import CollectConfig, collect
from esc_cli.runners import raybackend

# one worker runs every test that starts Ray: a second instance at the same time would break
# the checks that no Ray process is left (they look at every process of the machine)
pytestmark = pytest.mark.xdist_group("ray")

ray = pytest.importorskip("ray")

SMALL = {"learning_starts": 50, "target_network_frequency": 100, "batch_size": 8,
         "hidden": (16, 16)}


def config(**kw) -> ft.FinetuneConfig:
    return ft.FinetuneConfig(task="put-near", method="dqn", seeds=4, steps=2000,
                             eval_every=400, eval_episodes=2, hyper=SMALL, **kw)


def invoke(*args):
    return CliRunner().invoke(app, list(args))


def process_names() -> set[str]:
    names = set()
    for entry in Path("/proc").iterdir():
        try:
            names.add((entry / "comm").read_text().strip())
        except OSError:  # not a process, or it just ended
            pass
    return names


def no_ray_processes() -> bool:
    return not ray.is_initialized() and not {"raylet", "gcs_server"} & process_names()


# -- bad input: refused before Ray starts (these run first, with no Ray instance up) --------
@pytest.mark.parametrize("args, message", [
    (["finetune", "--task", "goal", "--method", "dqn", "--backend", "foo"],
     "--backend foo: unknown; choose one of local, ray"),
    (["collect", "--domains", "2", "--backend", "foo"], "--backend foo: unknown"),
    (["finetune", "--task", "goal", "--method", "dqn", "--backend", "ray",
      "--seeds-per-task", "0"], "--seeds-per-task 0: must be at least 1"),
    (["finetune", "--task", "goal", "--method", "dqn", "--backend", "ray",
      "--precision", "fp8"], "--precision fp8: unknown"),
    (["finetune", "--task", "goal", "--method", "dqn", "--backend", "ray",
      "--ray-address", "127.0.0.1:1"], "--ray-address 127.0.0.1:1: cannot join a Ray cluster"),
])
def test_bad_input_is_one_line_writes_nothing_and_leaves_no_ray(tmp_path, args, message):
    out = tmp_path / "out"
    result = invoke(*args, "--steps" if args[0] == "finetune" else "--samples-per-domain",
                    "10", "--out", str(out))
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())
    assert no_ray_processes()


def test_without_the_extra_backend_ray_names_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails, as when not installed
    for args in (["collect", "--domains", "2", "--samples-per-domain", "10"],
                 ["finetune", "--task", "goal", "--method", "dqn", "--steps", "10"]):
        result = invoke(*args, "--backend", "ray", "--out", str(tmp_path / "out"))
        assert result.exit_code == 2
        assert "pip install -e '.[ray]'" in result.output
        assert len(result.output.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


# -- on a real local Ray instance ------------------------------------------------------------
@pytest.fixture(scope="module")
def local_ray():
    os.environ.setdefault("RAY_worker_niceness", "0")  # as raybackend starts one
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"HF_HUB_OFFLINE": "1"}})
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The reference: the same 4 seeds side by side in this process."""
    with torch_threads(1):
        run, _ = ft.finetune(config(), out=tmp_path_factory.mktemp("local") / "run",
                             tensorboard=False)
    return run


def same_run(a, b) -> None:
    assert a.id == b.id  # the merged run is the local run's artifact
    assert (a.path / "curves.csv").read_text() == (b.path / "curves.csv").read_text()
    wa, wb = load_file(str(a.path / "model.safetensors")), load_file(str(b.path /
                                                                            "model.safetensors"))
    assert wa.keys() == wb.keys()
    for name in wa:  # the independence tolerance (README): 1e-6 on the weights
        assert torch.allclose(wa[name], wb[name], atol=1e-6, rtol=0), name


def test_collect_on_ray_is_byte_identical_to_local(tmp_path, local_ray):
    cfg = CollectConfig(domains=4, samples_per_domain=3000, episode_length=50)
    local, _ = collect(cfg, workers=2, out=tmp_path / "local", quiet=True)
    remote, _ = collect(cfg, workers=2, out=tmp_path / "ray", quiet=True, backend="ray")
    assert remote.id == local.id
    assert remote.manifest["files"] == local.manifest["files"]  # every chunk, byte for byte
    assert remote.manifest["runtime"]["backend"] == "ray"


def test_finetune_groups_on_ray_merge_into_the_local_run(tmp_path, local_ray, local_run):
    (run, skipped), = raybackend.finetune_runs([(config(), None, tmp_path / "run")],
                                               seeds_per_task=2, quiet=True,
                                               tensorboard=False)
    assert not skipped
    same_run(run, local_run)
    assert run.manifest["runtime"]["groups"] == ["seeds-0-1", "seeds-2-3"]
    assert run.metrics["retries"] == 0
    assert not (run.path / raybackend.GROUPS_DIR).exists()


def test_a_killed_worker_is_retried_from_its_checkpoint(tmp_path, local_ray, local_run):
    out = tmp_path / "run"
    groups = tmp_path / ".run.partial" / raybackend.GROUPS_DIR
    attempts = groups / f"seeds-0-1.{raybackend.ATTEMPTS_FILE}"
    checkpoint = groups / ".seeds-0-1.partial" / CHECKPOINT
    killed = {}

    def kill_at_first_checkpoint():
        end = time.monotonic() + 90
        while time.monotonic() < end and not killed:
            if checkpoint.is_file() and attempts.is_file():
                pid = json.loads(attempts.read_text().splitlines()[0])["pid"]
                os.kill(pid, signal.SIGKILL)
                killed["pid"] = pid
            time.sleep(0.02)

    killer = threading.Thread(target=kill_at_first_checkpoint)
    killer.start()
    (run, _), = raybackend.finetune_runs([(config(), None, out)], seeds_per_task=2,
                                         quiet=True, tensorboard=False)
    killer.join()
    assert killed, "the group ended before its worker could be killed"
    same_run(run, local_run)  # resumed from the checkpoint: the curves of a run never killed
    assert run.manifest["runtime"]["retries"] == {"seeds-0-1": 1, "seeds-2-3": 0}
    assert run.metrics["retries"] == 1


def test_a_worker_that_cannot_see_a_path_names_it(tmp_path):
    """What a group or domain task checks first: --out and the inputs on a shared filesystem."""
    missing = tmp_path / "not-shared" / "set"
    with pytest.raises(raysession.EscError, match="not-shared/set: not visible on worker"):
        raysession.need(missing)
