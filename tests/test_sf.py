"""`esc train-sf`: the TD target, the adversary's gradient, the JSD bound, the stage."""

from __future__ import annotations

import dataclasses
import shutil

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from esc_cli.base.artifacts import EscError
from esc_cli.base.data import open_dataset
from esc_cli.base.stage import CHECKPOINT
from esc_cli.cli import app
from esc_cli.pretrain import sf as sf_stage
from esc_cli.pretrain import vae as vae_stage
from esc_cli.pretrain.networks import (
    ONE_HOT_DIM,
    DomainClassifier,
    JSDDiscriminator,
    SFNet,
    jsd_mi,
    one_hot_view,
    scale_grad,
    within_domain_shuffle,
)

TINY = sf_stage.SFConfig(steps=40, batch_size=64, hidden=64, head_hidden=32,
                         eval_per_domain=70)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The tests' small matrices run fastest on one thread of a shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny_vae(tiny_dataset, tmp_path_factory):
    config = vae_stage.VAEConfig(latent_dim=6, hidden=64, steps=30, batch_size=64)
    artifact, _ = vae_stage.train_vae(config, tiny_dataset.path,
                                      out=tmp_path_factory.mktemp("vae") / "vae", quiet=True,
                                      threads=1)
    return artifact


def train(dataset, vae, out, config=TINY, **kwargs):
    return sf_stage.train_sf(config, dataset.path, vae.path, out=out, quiet=True, threads=1,
                             **kwargs)


@pytest.fixture(scope="module")
def tiny_sf(tiny_dataset, tiny_vae, tmp_path_factory):
    artifact, _ = train(tiny_dataset, tiny_vae, tmp_path_factory.mktemp("sf") / "sf")
    return artifact


@pytest.fixture(scope="module")
def real_obs(tiny_dataset):
    group = open_dataset(tiny_dataset)
    return torch.from_numpy(group["obs"][:]), torch.from_numpy(group["domain"][:].astype("int64"))


def test_sf_net_shapes_and_psi_picks_the_action():
    net = SFNet(latent_dim=5, hidden=16)
    obs = torch.randint(0, 3, (4, 7, 7, 3), dtype=torch.uint8)
    action = torch.tensor([0, 5, 2, 2])
    every = net(obs)
    assert every.shape == (4, 6, 5)
    psi = net.psi(obs, action)
    assert psi.shape == (4, 5)
    assert torch.equal(psi, every[torch.arange(4), action])


def test_td_target_on_a_hand_built_transition():
    phi = torch.tensor([[1.0, -2.0]])  # (1, d=2)
    next_psi = torch.arange(12, dtype=torch.float32).view(1, 6, 2)  # psi_target(x', a') per a'
    # mean over the 6 actions: [(0+2+...+10)/6, (1+3+...+11)/6] = [5, 6]
    target = sf_stage.td_target(phi, next_psi, torch.tensor([False]), gamma=0.5)
    assert torch.allclose(target, torch.tensor([[1.0 + 0.5 * 5, -2.0 + 0.5 * 6]]))
    terminal = sf_stage.td_target(phi, next_psi, torch.tensor([True]), gamma=0.5)
    assert torch.equal(terminal, phi)


def test_step_loss_is_the_td_error_of_the_target_network(real_obs):
    obs, domain = real_obs
    torch.manual_seed(0)
    heads = sf_stage.Heads(SFNet(4, 16), SFNet(4, 16), DomainClassifier(4, 3, 8),
                           JSDDiscriminator(4, 8))
    batch = {"obs": obs[:32], "next_obs": obs[1:33], "action": torch.arange(32) % 6,
             "domain": domain[:32], "terminated": torch.zeros(32, dtype=torch.bool)}
    phi = torch.randn(32, 4)
    _, parts = sf_stage.step_losses(heads, phi, batch, TINY, torch.Generator().manual_seed(0))
    with torch.no_grad():
        delta = (phi + TINY.gamma * heads.target(batch["next_obs"]).mean(1)
                 - heads.sf.psi(batch["obs"], batch["action"]))
    assert parts["td"] == pytest.approx(delta.pow(2).mean().item(), rel=1e-5)


def test_the_cumulant_is_phi_of_x_or_of_x_next(real_obs, tiny_dataset, tiny_vae, tiny_sf,
                                               tmp_path):
    obs, _ = real_obs
    batch = {"obs": obs[:4], "next_obs": obs[1:5]}
    assert torch.equal(sf_stage.cumulant_views(batch, "current"), obs[:4])  # Eq. 2-3
    assert torch.equal(sf_stage.cumulant_views(batch, "next"), obs[1:5])  # Eq. 1
    assert tiny_sf.config["cumulant"] == "current"  # the default
    nxt, _ = train(tiny_dataset, tiny_vae, tmp_path / "next",
                   config=dataclasses.replace(TINY, cumulant="next"))
    assert nxt.config["cumulant"] == "next" and nxt.id != tiny_sf.id  # recorded: a new id
    a, b = (load_file(str(art.path / "model.safetensors")) for art in (nxt, tiny_sf))
    assert any(not torch.equal(a[k], b[k]) for k in a)  # another target, other weights


def test_gradient_reversal_sends_the_adversary_gradient_to_psi_with_minus_lambda():
    torch.manual_seed(0)
    classifier = DomainClassifier(4, 3, 8)
    z = torch.randn(16, 4, requires_grad=True)
    y = torch.randint(0, 3, (16,))
    torch.nn.functional.cross_entropy(classifier(z), y).backward()
    plain_z, plain_w = z.grad.clone(), classifier.net[0].weight.grad.clone()
    z.grad = None
    classifier.zero_grad()
    torch.nn.functional.cross_entropy(classifier(scale_grad(z, -0.7)), y).backward()
    assert torch.allclose(z.grad, -0.7 * plain_z)  # psi ascends the classifier's loss
    assert torch.allclose(classifier.net[0].weight.grad, plain_w)  # q still descends it


def test_adversary_gradient_reaches_psi_parameters_with_the_right_sign(real_obs):
    """d(total)/d(theta_sf) with lambda_u minus the same with lambda_u = 0 must equal
    -lambda_u * dCE/d(theta_sf): psi is pushed to *raise* the classifier's loss."""
    obs, domain = real_obs
    rows = torch.arange(0, 2100, 33)
    batch = {"obs": obs[rows], "next_obs": obs[rows + 1], "action": rows % 6,
             "domain": domain[rows], "terminated": torch.zeros(len(rows), dtype=torch.bool)}
    phi = torch.zeros(len(rows), 4)
    torch.manual_seed(0)
    heads = sf_stage.Heads(SFNet(4, 16), SFNet(4, 16), DomainClassifier(4, 3, 8),
                           JSDDiscriminator(4, 8))

    def psi_grad(lambda_u):
        config = sf_stage.SFConfig(lambda_u=lambda_u, lambda_l=0.0)
        heads.sf.zero_grad()
        loss, _ = sf_stage.step_losses(heads, phi, batch, config, torch.Generator())
        loss.backward()
        return heads.sf.body[0].weight.grad.clone()

    with_adv, without = psi_grad(2.0), psi_grad(0.0)
    heads.sf.zero_grad()
    z = (1 - TINY.gamma) * heads.sf.psi(batch["obs"], batch["action"])
    torch.nn.functional.cross_entropy(heads.classifier(z), batch["domain"]).backward()
    ce_grad = heads.sf.body[0].weight.grad
    assert ce_grad.abs().sum() > 0
    assert torch.allclose(with_adv - without, -2.0 * ce_grad, atol=1e-6)


def test_jsd_estimate_bounds():
    big = torch.full((8,), 50.0)
    assert jsd_mi(big, -big).item() == pytest.approx(torch.log(torch.tensor(4.0)).item())
    assert jsd_mi(torch.zeros(8), torch.zeros(8)).item() == pytest.approx(0.0, abs=1e-6)


def test_jsd_estimate_separates_joint_from_shuffled_pairs(real_obs):
    """psi that depends on x: the estimate grows far above 0; psi independent of x: ~0."""
    obs, domain = real_obs
    x = one_hot_view(obs[:1024])  # (1024, 980)
    torch.manual_seed(0)
    informative = x @ torch.randn(ONE_HOT_DIM, 4) / 10  # (1024, 4) a function of x
    noise = torch.randn(1024, 4)
    estimates = {}
    for name, psi in (("informative", informative), ("noise", noise)):
        torch.manual_seed(0)
        disc = JSDDiscriminator(4, 32)
        optimizer = torch.optim.Adam(disc.parameters(), lr=3e-3)
        generator = torch.Generator().manual_seed(0)
        for _ in range(150):
            shuffled = within_domain_shuffle(domain[:1024], generator)
            mi = jsd_mi(disc(x, psi), disc(x, psi[shuffled]))
            optimizer.zero_grad()
            (-mi).backward()
            optimizer.step()
        with torch.no_grad():
            shuffled = within_domain_shuffle(domain[:1024], generator)
            estimates[name] = jsd_mi(disc(x, psi), disc(x, psi[shuffled])).item()
    assert estimates["informative"] > 0.6
    assert estimates["noise"] < 0.2


def test_within_domain_shuffle_stays_in_the_domain():
    domain = torch.tensor([2, 0, 2, 1, 0, 2, 0, 0, 7])
    perm = within_domain_shuffle(domain, torch.Generator().manual_seed(1))
    assert sorted(perm.tolist()) == list(range(9))
    assert torch.equal(domain[perm], domain)
    assert perm[3] == 3 and perm[8] == 8  # alone in their domains
    assert all(perm[i] != i for i in (0, 1, 2, 4, 5, 6, 7))


def test_train_sf_manifest_metrics_and_lineage(tiny_sf, tiny_dataset, tiny_vae):
    manifest = tiny_sf.manifest
    assert manifest["kind"] == "sf"
    assert manifest["config"]["latent_dim"] == 6
    assert manifest["inputs"]["dataset"]["id"] == tiny_dataset.id
    assert manifest["inputs"]["vae"]["id"] == tiny_vae.id
    assert tiny_sf.input_artifact("vae").id == tiny_vae.id
    metrics = manifest["metrics"]
    for name in ("td_loss", "mi_jsd", "domain_probe_accuracy", "domain_probe_accuracy_phi",
                 "samples_per_s"):
        assert name in metrics
    assert metrics["chance"] == pytest.approx(1 / 3)
    assert 0 <= metrics["domain_probe_accuracy"] <= 1
    assert not (tiny_sf.path / CHECKPOINT).exists()


def test_load_sf_round_trip(tiny_sf):
    net = sf_stage.load_sf(tiny_sf)
    assert not net.training
    saved = load_file(str(tiny_sf.path / "model.safetensors"))
    assert all(torch.equal(v, saved[k]) for k, v in net.state_dict().items())
    obs = torch.zeros(2, 7, 7, 3, dtype=torch.uint8)
    with torch.no_grad():
        assert net(obs).shape == (2, 6, 6)
        assert net.psi(obs, torch.tensor([1, 4])).shape == (2, 6)


def test_same_inputs_same_id_and_weights(tiny_dataset, tiny_vae, tiny_sf, tmp_path):
    again, skipped = train(tiny_dataset, tiny_vae, tmp_path / "again")
    assert not skipped and again.id == tiny_sf.id
    a = load_file(str(tiny_sf.path / "model.safetensors"))
    b = load_file(str(again.path / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert again.metrics["td_loss"] == tiny_sf.metrics["td_loss"]
    off, _ = train(tiny_dataset, tiny_vae, tmp_path / "off",
                   sf_stage.SFConfig(**{**vars(TINY), "lambda_u": 0.0}))
    assert off.id != tiny_sf.id


def interrupted_then_resumed(dataset, vae, out, config, monkeypatch):
    """Train with checkpoints every 25 steps, interrupted just before the evaluation (so
    nothing is committed), then resume with ``--resume``; returns the resumed artifact."""
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(sf_stage, "evaluate", interrupt)
        with pytest.raises(KeyboardInterrupt):
            train(dataset, vae, out, config, checkpoint_every=25)
    assert not out.exists()
    resumed, _ = train(dataset, vae, out, config, checkpoint_every=25, resume=True)
    return resumed


def test_interrupted_run_resumes_bit_identically(tiny_dataset, tiny_vae, tiny_sf, tmp_path,
                                                 monkeypatch):
    out = tmp_path / "sf"
    resumed = interrupted_then_resumed(tiny_dataset, tiny_vae, out, TINY, monkeypatch)
    assert resumed.metrics["steps_resumed_from"] == 25
    a = load_file(str(tiny_sf.path / "model.safetensors"))
    b = load_file(str(resumed.path / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert resumed.metrics["mi_jsd"] == tiny_sf.metrics["mi_jsd"]


def test_a_vae_of_another_observation_layout_is_refused(tiny_dataset, tiny_vae, tmp_path,
                                                        edit_manifest):
    other = tmp_path / "other_vae"
    shutil.copytree(tiny_vae.path, other)
    edit_manifest(other, lambda m: m["config"].update(obs_shape=[5, 5, 3]))
    with pytest.raises(EscError, match="trained on views of shape"):
        sf_stage.train_sf(TINY, tiny_dataset.path, other, out=tmp_path / "sf", quiet=True)
    assert not (tmp_path / "sf").exists() and not (tmp_path / ".sf.partial").exists()


runner = CliRunner()


def assert_refused(args, text, out):
    result = runner.invoke(app, ["train-sf", *map(str, args), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert text in result.output
    assert len(result.output.strip().splitlines()) <= 3
    assert not out.exists() and not (out.parent / f".{out.name}.partial").exists()


@pytest.mark.parametrize(("args", "text"), [
    (["--gamma", "1.5"], "--gamma 1.5"),
    (["--steps", "0"], "--steps 0"),
    (["--batch-size", "1"], "--batch-size 1"),
    (["--lambda-u", "-1"], "--lambda-u -1"),
    (["--lambda-l", "-0.5"], "--lambda-l -0.5"),
    (["--tau", "0"], "--tau 0"),
    (["--checkpoint-every", "0"], "--checkpoint-every 0"),
    (["--cumulant", "previous"], "--cumulant previous"),
    (["--adversary-steps", "0"], "--adversary-steps 0"),
])
def test_nonsense_sizes_are_refused(tiny_dataset, tiny_vae, tmp_path, args, text):
    assert_refused(["--dataset", tiny_dataset.path, "--vae", tiny_vae.path, *args], text,
                   tmp_path / "sf")


def test_wrong_kind_or_incomplete_inputs_are_refused(tiny_dataset, tiny_vae, tiny_sf, tmp_path):
    out = tmp_path / "sf"
    assert_refused(["--dataset", tiny_vae.path, "--vae", tiny_vae.path], "is a vae artifact",
                   out)
    assert_refused(["--dataset", tiny_dataset.path, "--vae", tiny_dataset.path],
                   "is a dataset artifact", out)
    assert_refused(["--dataset", tiny_dataset.path, "--vae", tiny_sf.path], "is an sf artifact",
                   out)
    no_weights = tmp_path / "no_weights"
    shutil.copytree(tiny_vae.path, no_weights)
    (no_weights / "model.safetensors").unlink()
    assert_refused(["--dataset", tiny_dataset.path, "--vae", no_weights],
                   "model.safetensors is missing", out)
    unfinished = tmp_path / "unfinished"
    shutil.copytree(tiny_vae.path, unfinished)
    (unfinished / "manifest.json").unlink()
    assert_refused(["--dataset", tiny_dataset.path, "--vae", unfinished], "no manifest.json",
                   out)


def test_the_adversary_options_keep_old_ids_and_are_recorded_when_set(tiny_sf):
    """adversary_norm / adversary_steps (ours) are left out of the config at their defaults,
    so the sf artifacts made before them (the shipped paper set's included) keep their ids."""
    assert "adversary_norm" not in tiny_sf.config and "adversary_steps" not in tiny_sf.config
    from esc_cli.base.configfields import recorded
    values = recorded(dataclasses.replace(TINY, adversary_norm=True, adversary_steps=3))
    assert values["adversary_norm"] is True and values["adversary_steps"] == 3


def test_a_standardising_adversary_sees_psi_up_to_its_scale():
    """With adversary_norm the classifier's logits do not change when psi is scaled and
    shifted (the probe's view: standardised inputs), and its gradient still reaches psi."""
    torch.manual_seed(0)
    classifier = DomainClassifier(6, 4, 16, standardise=True)
    psi = torch.randn(32, 6, requires_grad=True)
    logits = classifier(psi)
    assert torch.allclose(classifier(psi * 20 + 3), logits, atol=1e-4)
    logits.sum().backward()
    assert psi.grad is not None and psi.grad.abs().sum() > 0


def test_own_adversary_steps_fit_the_classifier_and_resume_exactly(tiny_dataset, tiny_vae,
                                                                    tmp_path, monkeypatch):
    """adversary_steps=4 with adversary_norm: the stage trains (its own optimizer for the
    classifier, checkpointed with it), and an interrupted run resumes to the same weights."""
    config = dataclasses.replace(TINY, adversary_norm=True, adversary_steps=4)
    whole, _ = train(tiny_dataset, tiny_vae, tmp_path / "whole", config)
    assert whole.config["adversary_steps"] == 4
    resumed = interrupted_then_resumed(tiny_dataset, tiny_vae, tmp_path / "cut", config,
                                       monkeypatch)
    assert resumed.metrics["steps_resumed_from"] == 25 and resumed.id == whole.id
    a = load_file(str(whole.path / "model.safetensors"))
    b = load_file(str(resumed.path / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
