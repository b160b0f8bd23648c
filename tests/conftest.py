"""Shared fixtures: tiny but real artifacts, made once per test run."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

TINY_DOMAINS = 3
TINY_SAMPLES_PER_DOMAIN = 700  # 3 x 700 = 2,100 samples: every stage runs in seconds


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A real 3-domain dataset artifact (collect on real minigrid envs, real zarr)."""
    from esc_cli.pretrain.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("artifacts") / "dataset"
    config = CollectConfig(
        domains=TINY_DOMAINS, samples_per_domain=TINY_SAMPLES_PER_DOMAIN, episode_length=50, seed=0
    )
    artifact, _ = collect(config, workers=1, out=out, quiet=True)
    return artifact


@pytest.fixture(scope="session")
def tiny_set(tiny_dataset, tmp_path_factory):
    """A real vae -> sf -> set chain on the tiny dataset, with tiny step counts."""
    from esc_cli.pretrain.embodied_set import BuildSetConfig, build_set
    from esc_cli.pretrain.sf import SFConfig, train_sf
    from esc_cli.pretrain.vae import VAEConfig, train_vae

    root = tmp_path_factory.mktemp("pretrained")
    vae, _ = train_vae(VAEConfig(latent_dim=8, hidden=32, steps=20, batch_size=64,
                                 eval_per_domain=20), tiny_dataset.path, out=root / "vae",
                       quiet=True, threads=1)
    sf, _ = train_sf(SFConfig(steps=20, batch_size=64, hidden=32, head_hidden=16,
                              eval_per_domain=20), tiny_dataset.path, vae.path,
                     out=root / "sf", quiet=True, threads=1)
    built, _ = build_set(BuildSetConfig(k=12, max_iter=5), tiny_dataset.path, sf.path,
                         out=root / "set", quiet=True)
    return built


@pytest.fixture(scope="session")
def tiny_fb(tiny_dataset, tmp_path_factory):
    """Real fb artifacts on the tiny dataset: F and B trained a little, and their untrained
    control (--steps 0), the same config otherwise."""
    from esc_cli.pretrain.fb import FBConfig, train_fb

    root = tmp_path_factory.mktemp("fb")
    config = FBConfig(z_dim=8, hidden=32, backward_hidden=32, batch_size=32, steps=60)
    trained, _ = train_fb(config, tiny_dataset.path, out=root / "fb", quiet=True, threads=1)
    control, _ = train_fb(replace(config, steps=0), tiny_dataset.path, out=root / "fb0",
                          quiet=True, threads=1)
    return trained, control


@pytest.fixture(scope="session")
def smoke_pipeline(tmp_path_factory):
    """``esc pipeline --scale smoke`` run once for the whole test run (about 25 s): its output
    directory and the CLI result. Tests read it; a test that changes things copies it."""
    from typer.testing import CliRunner

    from esc_cli.cli import app

    out = tmp_path_factory.mktemp("pipeline") / "pipe"
    result = CliRunner().invoke(app, ["pipeline", "--scale", "smoke", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, result


@pytest.fixture
def edit_manifest():
    """``edit_manifest(path, edit)``: see :func:`rewrite_manifest`."""
    return rewrite_manifest


def rewrite_manifest(path, edit) -> None:
    """Change an artifact's manifest by hand as a *consistent* other artifact would have it:
    ``edit(manifest)``, then the id recomputed from the edited config (a hand edit that
    leaves the old id is damage, tested on its own)."""
    from esc_cli.base.artifacts import expected_id

    manifest = json.loads((path / "manifest.json").read_text())
    edit(manifest)
    manifest["id"] = expected_id(manifest)
    (path / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture
def finetune_interrupt(monkeypatch):
    """``.at(step)``: from then on a finetune run raises KeyboardInterrupt (as Ctrl-C would)
    when it reaches ``step``; ``.off()`` lets runs go on again."""
    from esc_cli.downstream.runner import Runner

    plain_step = Runner.env_step

    class Interrupt:
        def at(self, step: int) -> None:
            def interrupted(runner, actions):
                if runner.step == step:
                    raise KeyboardInterrupt
                plain_step(runner, actions)

            monkeypatch.setattr(Runner, "env_step", interrupted)

        def off(self) -> None:
            monkeypatch.setattr(Runner, "env_step", plain_step)

    return Interrupt()
