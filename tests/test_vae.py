"""`esc train-vae`: one-hot encoding, the VAE, the stage's artifact, resume, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from esc_cli.base.artifacts import EscError
from esc_cli.base.stage import CHECKPOINT
from esc_cli.cli import app
from esc_cli.pretrain import vae as vae_stage
from esc_cli.pretrain.networks import CATEGORIES, ONE_HOT_DIM, VAE, one_hot_view

TINY = vae_stage.VAEConfig(latent_dim=8, hidden=64, steps=40, batch_size=64,
                           eval_per_domain=100)


def train(dataset, out, config=TINY, **kwargs):
    return vae_stage.train_vae(config, dataset.path, out=out, quiet=True, threads=1, **kwargs)


@pytest.fixture(scope="module")
def tiny_vae(tiny_dataset, tmp_path_factory):
    artifact, _ = train(tiny_dataset, tmp_path_factory.mktemp("vae") / "vae")
    return artifact


def test_one_hot_view_marks_one_category_per_channel():
    obs = torch.tensor([[[[10, 5, 2]] * 7] * 7, [[[0, 0, 0]] * 7] * 7], dtype=torch.uint8)
    x = one_hot_view(obs)  # (2, 980)
    assert x.shape == (2, ONE_HOT_DIM) == (2, 49 * sum(CATEGORIES))
    cells = x.view(2, 49, 20)
    assert torch.equal(cells.sum(-1), torch.full((2, 49), 3.0))
    assert cells[0, 0].nonzero().flatten().tolist() == [10, 11 + 5, 17 + 2]
    assert cells[1, 0].nonzero().flatten().tolist() == [0, 11, 17]


def test_vae_shapes():
    model = VAE(latent_dim=5, hidden=16)
    obs = torch.randint(0, 3, (4, 7, 7, 3), dtype=torch.uint8)
    assert model.encode_mean(obs).shape == (4, 5)
    logits = model.decode(torch.zeros(4, 5))
    assert [t.shape for t in logits] == [(4, 49, 11), (4, 49, 6), (4, 49, 3)]
    loss, parts = model.loss(obs)
    assert loss.ndim == 0 and parts["kl"] >= 0


def test_train_vae_writes_a_model_and_metrics(tiny_vae, tiny_dataset):
    manifest = tiny_vae.manifest
    assert manifest["kind"] == "vae"
    assert manifest["inputs"]["dataset"]["id"] == tiny_dataset.id
    assert manifest["config"]["latent_dim"] == 8
    assert manifest["config"]["obs_shape"] == [7, 7, 3]
    metrics = manifest["metrics"]
    for name in ("elbo", "recon_accuracy_object", "recon_accuracy_color",
                 "recon_accuracy_state", "samples_per_s"):
        assert name in metrics
    assert metrics["elbo"] < 0
    assert 0 <= metrics["recon_accuracy_object"] <= 1
    assert metrics["heldout_samples"] == 3 * 70  # the last 10% of each domain's 700 rows
    assert not (tiny_vae.path / CHECKPOINT).exists()


def test_training_lowers_the_heldout_loss(tiny_dataset, tiny_vae, tmp_path):
    untrained = vae_stage.VAEConfig(**{**vars(TINY), "steps": 1})
    first, _ = train(tiny_dataset, tmp_path / "one", untrained)
    assert tiny_vae.metrics["elbo"] > first.metrics["elbo"] + 20


def test_load_vae_round_trip(tiny_vae):
    model = vae_stage.load_vae(tiny_vae)
    assert not model.training
    saved = load_file(str(tiny_vae.path / "model.safetensors"))
    for name, value in model.state_dict().items():
        assert torch.equal(value, saved[name])
    obs = torch.zeros(3, 7, 7, 3, dtype=torch.uint8)
    assert model.encode_mean(obs).shape == (3, 8)
    assert vae_stage.load_vae(str(tiny_vae.path)).encode_mean(obs).equal(model.encode_mean(obs))


def test_same_inputs_same_id_and_weights_and_skip(tiny_dataset, tiny_vae, tmp_path):
    again, skipped = train(tiny_dataset, tmp_path / "again")
    assert not skipped and again.id == tiny_vae.id
    a = load_file(str(tiny_vae.path / "model.safetensors"))
    b = load_file(str(again.path / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    _, skipped = train(tiny_dataset, tmp_path / "again")
    assert skipped
    other, _ = train(tiny_dataset, tmp_path / "seed1", vae_stage.VAEConfig(**{**vars(TINY),
                                                                              "seed": 1}))
    assert other.id != tiny_vae.id


def test_interrupted_run_leaves_no_artifact_and_resumes_bit_identically(
        tiny_dataset, tiny_vae, tmp_path, monkeypatch):
    out = tmp_path / "vae"

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:  # dies after training, before the artifact is made
        patch.setattr(vae_stage, "evaluate", interrupt)
        with pytest.raises(KeyboardInterrupt):
            train(tiny_dataset, out, checkpoint_every=15)
    assert not (out / "manifest.json").exists()
    partial = out.parent / ".vae.partial"
    assert (partial / CHECKPOINT).exists()
    resumed, _ = train(tiny_dataset, out, checkpoint_every=15, resume=True)
    assert resumed.metrics["steps_resumed_from"] == 30
    assert resumed.id == tiny_vae.id
    a = load_file(str(tiny_vae.path / "model.safetensors"))
    b = load_file(str(resumed.path / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert resumed.metrics["elbo"] == tiny_vae.metrics["elbo"]
    assert not partial.exists()


runner = CliRunner()


def run_cli(*args):
    return runner.invoke(app, ["train-vae", *map(str, args)])


def assert_one_line_error(result, text):
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert text in result.output
    assert len(result.output.strip().splitlines()) <= 3  # one message, soft-wrapped at most


@pytest.mark.parametrize(("args", "text"), [
    (["--steps", "0"], "--steps 0"),
    (["--latent-dim", "0"], "--latent-dim 0"),
    (["--batch-size", "-5"], "--batch-size -5"),
    (["--lr", "0"], "--lr 0"),
    (["--holdout", "1.5"], "--holdout 1.5"),
    (["--batch-size", "100000"], "--batch-size 100000"),
    (["--device", "tpu"], "--device tpu"),
])
def test_bad_sizes_are_refused(tiny_dataset, tmp_path, args, text):
    out = tmp_path / "vae"
    result = run_cli("--dataset", tiny_dataset.path, "--out", out, *args)
    assert_one_line_error(result, text)
    assert not out.exists() and not (tmp_path / ".vae.partial").exists()


def test_wrong_or_incomplete_dataset_is_refused(tiny_dataset, tiny_vae, tmp_path):
    out = tmp_path / "vae"
    assert_one_line_error(run_cli("--dataset", tmp_path / "nope", "--out", out), "no such")
    assert_one_line_error(run_cli("--dataset", tiny_vae.path, "--out", out),
                          "is a vae artifact")
    broken = tmp_path / "broken"
    broken.mkdir()
    shutil.copy(tiny_dataset.path / "manifest.json", broken / "manifest.json")
    assert_one_line_error(run_cli("--dataset", broken, "--out", out), "is damaged: data.zarr/")
    half = tmp_path / "half"
    shutil.copytree(tiny_dataset.path, half)
    (half / "manifest.json").unlink()
    assert_one_line_error(run_cli("--dataset", half, "--out", out), "no manifest.json")
    assert not out.exists() and not (tmp_path / ".vae.partial").exists()


def test_cli_trains_and_prints_json(tiny_dataset, tmp_path):
    out = tmp_path / "vae"
    result = runner.invoke(app, ["train-vae", "--dataset", str(tiny_dataset.path), "--steps",
                                 "3", "--latent-dim", "4", "--hidden", "16", "--threads", "1",
                                 "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    manifest = json.loads(result.stdout)
    assert manifest["config"]["latent_dim"] == 4 and (out / "model.safetensors").exists()
    assert np.isfinite(manifest["metrics"]["elbo"])


def test_load_vae_refuses_a_damaged_artifact(tiny_vae, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_vae.path, copy)
    (copy / "model.safetensors").unlink()
    with pytest.raises(EscError, match="model.safetensors is missing"):
        vae_stage.load_vae(copy)
