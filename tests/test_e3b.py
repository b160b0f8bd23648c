"""E3B's elliptical episodic bonus over a pre-trained embedding (bonus_over=e3b-*), its
control over a random encoder, and the inverse-dynamics stage (esc train-idm)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from esc_cli.base.device import torch_threads
from esc_cli.cli import app
from esc_cli.downstream import finetune as ft
from esc_cli.downstream.pretrained import open_pretrained
from esc_cli.downstream.runner import Runner
from esc_cli.envs import resolve_task
from esc_cli.methods.registry import make_hyper
from esc_cli.pretrain import idm as idm_stage
from esc_cli.rl.e3b import EllipticalBonus

FAST = {"learning_starts": 50, "target_network_frequency": 100, "batch_size": 8,
        "hidden": (16, 16), "bonus": 0.1}


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def tiny_idm(tiny_dataset, tmp_path_factory):
    config = idm_stage.IDMConfig(dim=8, hidden=32, steps=300, batch_size=64)
    art, _ = idm_stage.train_idm(config, tiny_dataset.path, quiet=True, threads=1,
                                 out=tmp_path_factory.mktemp("idm") / "idm", tensorboard=False)
    return art


def bonus_of(lam: float, dim: int, features: torch.Tensor, seeds=(0,)) -> EllipticalBonus:
    hyper = make_hyper("dqn", {"bonus": 1.0, "bonus_over": "e3b-random", "e3b_lambda": lam})
    return EllipticalBonus(hyper, list(seeds), lambda: features, dim)


def test_the_bonus_on_a_repeated_unit_feature_falls_as_one_over_lambda_plus_n():
    bonus = bonus_of(0.1, 1, torch.ones(1, 1))
    got = [bonus.rewards(0, [bonus.key(0, None, 0, None, 0)])[0] for _ in range(6)]
    np.testing.assert_allclose(got, [1 / (0.1 + n) for n in range(6)], rtol=1e-12)


def test_e3b_norm_divides_each_bonus_by_the_running_std_of_the_seeds_bonuses():
    """Raw bonuses 1 / (lambda + n) on a repeated unit feature; normalised, the n-th is divided
    by the population std of the first n + 1 (the first, of spread 0, stays as it is), and
    the moments run on across episodes and apart per seed."""
    hyper = make_hyper("dqn", {"bonus": 2.0, "bonus_over": "e3b-random", "e3b_lambda": 0.1,
                               "e3b_norm": True})
    bonus = EllipticalBonus(hyper, [0, 1], lambda: torch.ones(1, 1), 1)
    raw = np.array([1 / (0.1 + n) for n in range(5)])
    got = [bonus.rewards(0, [bonus.key(0, None, 0, None, 0)] * 2) for _ in range(5)]
    want = [2.0 * raw[0]] + [2.0 * raw[n] / raw[:n + 1].std() for n in range(1, 5)]
    np.testing.assert_allclose([g[0] for g in got], want, rtol=1e-12)
    np.testing.assert_allclose([g[1] for g in got], want, rtol=1e-12)
    bonus.episode_ended(0)  # C resets, the moments do not
    again = bonus.rewards(0, [bonus.key(0, None, 0, None, 0)] * 2)
    seen = np.append(raw, raw[0])
    np.testing.assert_allclose(again[0], 2.0 * raw[0] / seen.std(), rtol=1e-12)
    np.testing.assert_allclose(again[1], 2.0 / (0.1 + 5) / np.append(raw, 1 / 5.1).std(),
                               rtol=1e-12)


def test_the_bonus_resets_each_episode_and_per_seed():
    features = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    bonus = bonus_of(1.0, 2, features, seeds=(0, 1))
    first = bonus.rewards(0, [bonus.key(0, None, 0, None, 0), bonus.key(1, None, 1, None, 0)])
    np.testing.assert_allclose(first, [1.0, 4.0])  # |phi|^2 / lambda
    again = bonus.rewards(1, [bonus.key(0, None, 0, None, 0), bonus.key(1, None, 0, None, 0)])
    np.testing.assert_allclose(again, [0.5, 1.0])  # seed 0 saw it; seed 1's is new to it
    bonus.episode_ended(0)
    reset = bonus.rewards(2, [bonus.key(0, None, 0, None, 0), bonus.key(1, None, 0, None, 0)])
    np.testing.assert_allclose(reset, [1.0, 0.5])  # seed 0 starts again, seed 1 goes on


def small(seeds: int, over: str, seed: int = 0, steps: int = 400, **kw) -> ft.FinetuneConfig:
    return ft.FinetuneConfig(task="put-near", method="dqn", seeds=seeds, steps=steps,
                             eval_every=200, eval_episodes=3, seed=seed,
                             hyper={**FAST, "bonus_over": over}, **kw)


def runner(config: ft.FinetuneConfig, set_path=None) -> Runner:
    spec = resolve_task(config.task, config.room_size, config.boxes, config.max_episode_steps)
    hyper = make_hyper(config.method, config.hyper)
    return Runner(config, spec, hyper,
                  open_pretrained(config.method, set_path, hyper, idm_path=config.idm))


@pytest.mark.parametrize("over", ["e3b-vae", "e3b-random", "e3b-idm"])
def test_an_e3b_seed_is_the_same_alone_or_among_others(tiny_set, tiny_idm, over):
    idm = str(tiny_idm.path) if over == "e3b-idm" else None
    lone = runner(small(1, over, seed=1, idm=idm), tiny_set.path)
    many = runner(small(3, over, seed=0, idm=idm), tiny_set.path)
    rows_lone, _ = ft.train(lone)
    rows_many, _ = ft.train(many)
    assert rows_lone == [row for row in rows_many if row[0] == 1]
    np.testing.assert_allclose(lone.bonus.inverse[0], many.bonus.inverse[1], atol=1e-9)
    for k, v in lone.agent.q.seed_state(0).items():
        torch.testing.assert_close(v, many.agent.q.seed_state(1)[k], atol=1e-6, rtol=0)


def test_the_control_differs_in_its_encoder_alone(tiny_set, tmp_path):
    """e3b-random: the set's VAE's encoder shape at random weights; e3b-vae: the set's VAE.
    The two run configs differ in bonus_over alone, their inputs not at all."""
    arm = runner(small(1, "e3b-vae"), tiny_set.path)
    control = runner(small(1, "e3b-random"), tiny_set.path)
    assert arm.views.values["e3b"].shape == control.views.values["e3b"].shape
    assert not torch.allclose(arm.views.values["e3b"], control.views.values["e3b"])
    a = ft.prepare_run(small(1, "e3b-vae"), tiny_set.path, tmp_path / "a", False, {})[3]
    b = ft.prepare_run(small(1, "e3b-random"), tiny_set.path, tmp_path / "b", False, {})[3]
    diff = {k for k in a.config["hyper"] if a.config["hyper"][k] != b.config["hyper"][k]}
    assert diff == {"bonus_over"} and a.inputs.keys() == b.inputs.keys() == {"vae"}
    assert a.inputs["vae"].id == b.inputs["vae"].id


@pytest.mark.parametrize("norm", [False, True])
def test_e3b_resumes_exactly(tiny_set, tmp_path, finetune_interrupt, norm):
    config = small(2, "e3b-vae", steps=600)
    config.hyper["e3b_norm"] = norm
    whole, _ = ft.finetune(config, tiny_set.path, out=tmp_path / "whole", quiet=True)
    finetune_interrupt.at(500)
    with pytest.raises(KeyboardInterrupt):
        ft.finetune(config, tiny_set.path, out=tmp_path / "cut", quiet=True)
    finetune_interrupt.off()
    resumed, _ = ft.finetune(config, tiny_set.path, out=tmp_path / "cut", quiet=True,
                             resume=True)
    assert (resumed.path / "curves.csv").read_text() == (whole.path / "curves.csv").read_text()
    a, b = load_file(whole.path / "model.safetensors"), load_file(resumed.path /
                                                                   "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def invoke(*args) -> object:
    return CliRunner().invoke(app, [*map(str, args)])


@pytest.mark.parametrize(("args", "text"), [
    (["--hp", "bonus=0.1", "--hp", "bonus_over=e3b-pca"], "must be one of prototype"),
    (["--hp", "bonus=0.1", "--hp", "bonus_over=e3b-vae"], "bonus_over=e3b-vae needs --set"),
    (["--hp", "bonus=0.1", "--hp", "bonus_over=e3b-idm"], "bonus_over=e3b-idm needs --idm"),
    (["--hp", "bonus=0.1", "--hp", "bonus_over=e3b-random", "--hp", "e3b_lambda=0"],
     "e3b_lambda=0.0: must be positive"),
    (["--hp", "e3b_norm=true"], "e3b_norm=true: normalises E3B's bonus, so it needs"),
])
def test_bad_e3b_input_is_one_line_and_writes_nothing(tmp_path, args, text):
    out = tmp_path / "run"
    result = invoke("finetune", "--task", "put-near", "--method", "dqn", "--steps", 200,
                    *args, "--out", out)
    assert result.exit_code == 2, result.output
    assert text in result.output and len(result.output.strip().splitlines()) == 1
    assert not out.exists()


# -- esc train-idm --------------------------------------------------------------------------
def test_train_idm_learns_the_action_above_chance_and_verifies(tiny_idm, tiny_dataset):
    m = tiny_idm.metrics
    assert tiny_idm.kind == "idm" and tiny_idm.inputs["dataset"]["id"] == tiny_dataset.id
    assert m["train_accuracy_last"] > 2 * m["chance"]  # turns and moves are seen in x -> x'
    assert invoke("verify", tiny_idm.path).exit_code == 0
    phi = idm_stage.load_idm(tiny_idm.path).encode(torch.zeros(2, 7, 7, 3, dtype=torch.uint8))
    assert phi.shape == (2, 8)


def test_train_idm_resumes_bit_identically(tiny_dataset, tmp_path, monkeypatch):
    config = idm_stage.IDMConfig(dim=8, hidden=32, steps=60, batch_size=32)
    kw = {"quiet": True, "checkpoint_every": 20, "tensorboard": False}
    whole, _ = idm_stage.train_idm(config, tiny_dataset.path, out=tmp_path / "whole", **kw)
    plain, calls = idm_stage.Learner.step, []

    def interrupted(self, batch):
        calls.append(1)
        if len(calls) == 45:
            raise KeyboardInterrupt
        return plain(self, batch)

    with monkeypatch.context() as patch:
        patch.setattr(idm_stage.Learner, "step", interrupted)
        with pytest.raises(KeyboardInterrupt):
            idm_stage.train_idm(config, tiny_dataset.path, out=tmp_path / "cut", **kw)
    resumed, _ = idm_stage.train_idm(config, tiny_dataset.path, out=tmp_path / "cut",
                                     resume=True, **kw)
    assert resumed.metrics["steps_resumed_from"] == 40
    a, b = load_file(whole.path / "model.safetensors"), load_file(resumed.path /
                                                                   "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize(("args", "text"), [(["--dim", "0"], "--dim 0"),
                                            (["--samples", "99999"], "--samples 99999")])
def test_train_idm_refuses_bad_input(tiny_dataset, tiny_set, tmp_path: Path, args, text):
    out = tmp_path / "idm"
    for dataset, message in ((tiny_dataset.path, text), (tiny_set.path, "is a set artifact")):
        result = invoke("train-idm", "--dataset", dataset, *(args if dataset ==
                        tiny_dataset.path else []), "--steps", 5, "--out", out)
        assert result.exit_code == 2 and message in result.output, result.output
        assert not out.exists()
