"""TensorBoard event files of train-vae, train-sf and finetune, read back with TensorBoard's
own reader: the tags, the values beside the manifest's, --no-tensorboard, the id, resume."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing.plugin_event_multiplexer import EventMultiplexer
from typer.testing import CliRunner

from esc_cli.base.device import torch_threads
from esc_cli.base.tblog import TB_DIR
from esc_cli.cli import app
from esc_cli.downstream import finetune as ft
from esc_cli.methods.registry import PAPER_METHODS as METHODS
from esc_cli.methods.registry import make_hyper
from esc_cli.pretrain.sf import SFConfig, train_sf
from esc_cli.pretrain.vae import VAEConfig, train_vae
from esc_cli.rl.schedules import epsilon

pytestmark = pytest.mark.xdist_group("smoke_pipeline")  # built once, on one worker

runner = CliRunner()
VAE = VAEConfig(latent_dim=4, hidden=16, steps=120, batch_size=32, eval_per_domain=20)
SF = SFConfig(steps=120, batch_size=32, hidden=16, head_hidden=8, eval_per_domain=20)


def scalars(artifact_dir) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] of the event files in an artifact's tensorboard/."""
    acc = EventAccumulator(str(artifact_dir / TB_DIR), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def event_files(artifact) -> list[str]:
    return [name for name in artifact.manifest["files"] if name.startswith(f"{TB_DIR}/")]


@pytest.fixture(scope="module")
def vae_sf(tiny_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("tb")
    vae, _ = train_vae(VAE, tiny_dataset.path, out=root / "vae", quiet=True, threads=1)
    sf, _ = train_sf(SF, tiny_dataset.path, vae.path, out=root / "sf", quiet=True, threads=1)
    return vae, sf


def test_vae_logs_losses_and_heldout_metrics(vae_sf):
    vae, _ = vae_sf
    assert event_files(vae)  # listed (and hashed) in the manifest like every data file
    logged = scalars(vae.path)
    for tag in ("loss/neg_elbo", "loss/recon_nll", "loss/kl", "train/samples_per_s"):
        assert [step for step, _ in logged[tag]] == [50, 100, 120], tag
    for name in ("elbo", "recon_nll", "recon_accuracy_object"):
        (step, value), = logged[f"heldout/{name}"]
        assert step == 120 and value == pytest.approx(vae.metrics[name], abs=1e-4)
    assert vae.manifest["runtime"]["tensorboard"] is True


def test_sf_logs_td_mi_and_probe(vae_sf):
    _, sf = vae_sf
    logged = scalars(sf.path)
    for tag in ("loss/td", "loss/adversary_ce", "train/mi_jsd", "train/adversary_accuracy"):
        assert [step for step, _ in logged[tag]] == [50, 100, 120], tag
    for name in ("mi_jsd", "domain_probe_accuracy", "domain_probe_accuracy_phi", "td_loss"):
        (step, value), = logged[f"heldout/{name}"]
        assert step == 120 and value == pytest.approx(sf.metrics[name], abs=1e-4)


def test_no_tensorboard_writes_none_and_keeps_the_id(tiny_dataset, vae_sf, tmp_path):
    vae, _ = vae_sf
    result = runner.invoke(app, ["train-vae", "--dataset", str(tiny_dataset.path),
                                 "--latent-dim", "4", "--hidden", "16", "--steps", "120",
                                 "--batch-size", "32", "--threads", "1", "--no-tensorboard",
                                 "--out", str(tmp_path / "vae"), "--json"])
    assert result.exit_code == 0, result.output
    quiet = tmp_path / "vae"
    assert not (quiet / TB_DIR).exists()
    from esc_cli.base.artifacts import open_artifact

    plain = open_artifact(quiet)
    assert plain.manifest["runtime"]["tensorboard"] is False and not event_files(plain)
    # the flag is runtime, not config: the artifact is the same one, logging or not.
    # (VAE's eval_per_domain differs from the CLI default, so compare against a twin run.)
    twin, _ = train_vae(VAEConfig(latent_dim=4, hidden=16, steps=120, batch_size=32),
                        tiny_dataset.path, out=tmp_path / "twin", quiet=True, threads=1)
    assert twin.id == plain.id and event_files(twin)
    assert vae.id != plain.id  # (the fixture's config is another one)


def run_config(steps: int = 600) -> ft.FinetuneConfig:
    return ft.FinetuneConfig(task="put-near", method="dqn-no-text", seeds=2, steps=steps,
                             eval_every=200, eval_episodes=3,
                             hyper={"learning_starts": 50, "target_network_frequency": 100,
                                    "batch_size": 8, "hidden": (16, 16)})


def test_finetune_logs_success_per_seed_return_epsilon_and_rate(tmp_path):
    with torch_threads(1):
        run, _ = ft.finetune(run_config(), out=tmp_path / "run", quiet=True)
    logged = scalars(run.path)
    with (run.path / "curves.csv").open() as file:
        rows = list(csv.DictReader(file))
    for seed in (0, 1):
        assert logged[f"eval/success_rate/seed_{seed}"] == [
            (int(r["step"]), pytest.approx(float(r["success_rate"])))
            for r in rows if int(r["seed"]) == seed]
    mean = [(s, np.mean([float(r["success_rate"]) for r in rows if int(r["step"]) == s]))
            for s in (200, 400, 600)]
    assert logged["eval/success_rate_mean"] == [(s, pytest.approx(m)) for s, m in mean]
    assert [s for s, _ in logged["eval/mean_return"]] == [200, 400, 600]
    hyper = make_hyper("dqn-no-text", run_config().hyper)
    assert logged["train/epsilon"] == [(s, pytest.approx(epsilon(hyper, 600, s - 1)))
                                       for s in (250, 500, 600)]
    assert all(v > 0 for _, v in logged["train/env_steps_per_s"])
    assert [s for s, _ in logged["loss/q_loss"]] == [250, 500, 600]
    # put-near episodes last at most 100 steps: each seed ends at least 6 in 600 steps
    assert sum(v for _, v in logged["train/episodes_ended"]) >= 2 * 600 // 100
    returns = [v for _, v in logged["train/episodic_return"]]
    assert returns and all(0 <= v <= 10.1 for v in returns)  # 0.1 for the key, 10 for success


def test_resumed_run_logs_every_step_once(tmp_path, finetune_interrupt):
    """Interrupted at step 500 (checkpoint at 400), resumed: the points the first attempt
    logged after step 400 are purged, so each step appears once, as in one whole run."""
    finetune_interrupt.at(500)
    out = tmp_path / "run"
    with torch_threads(1), pytest.raises(KeyboardInterrupt):
        ft.finetune(run_config(), out=out, quiet=True)
    first = scalars(tmp_path / ".run.partial")
    assert [s for s, _ in first["train/epsilon"]] == [250, 500]  # 500: after the checkpoint
    finetune_interrupt.off()
    with torch_threads(1):
        resumed, _ = ft.finetune(run_config(), out=out, quiet=True, resume=True)
    assert len(event_files(resumed)) == 2  # one file per attempt
    logged = scalars(resumed.path)
    assert [s for s, _ in logged["train/epsilon"]] == [250, 500, 600]
    assert [s for s, _ in logged["eval/success_rate_mean"]] == [200, 400, 600]


def test_a_fresh_start_drops_an_abandoned_attempts_events(tmp_path, finetune_interrupt):
    finetune_interrupt.at(500)
    with torch_threads(1), pytest.raises(KeyboardInterrupt):
        ft.finetune(run_config(), out=tmp_path / "run", quiet=True)
    finetune_interrupt.off()
    with torch_threads(1):
        again, _ = ft.finetune(run_config(), out=tmp_path / "run", quiet=True)  # no --resume
    assert len(event_files(again)) == 1


def test_tensorboard_sees_every_training_run_of_a_pipeline(smoke_pipeline):
    out, _ = smoke_pipeline
    runs = EventMultiplexer().AddRunsFromDirectory(str(out)).Runs()
    expected = {f"vae/{TB_DIR}", f"sf/{TB_DIR}", *(f"runs/{m}/{TB_DIR}" for m in METHODS)}
    assert set(runs) == expected
