"""Variants of ours: the annealed mix, shaping from V_proj, the count bonus."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
from test_protocol import fixed_batch  # noqa: E402 (one hand-built batch for both)
from typer.testing import CliRunner

from esc_cli.base.device import torch_threads
from esc_cli.cli import app
from esc_cli.downstream import finetune as ft
from esc_cli.downstream.pretrained import Pretrained, open_pretrained
from esc_cli.downstream.runner import Runner
from esc_cli.envs import resolve_task
from esc_cli.methods import dqn, dqn_embodied
from esc_cli.methods.registry import make_hyper
from esc_cli.rl.bonus import CountBonus
from esc_cli.rl.qnets import per_seed_loss
from esc_cli.rl.schedules import annealed

FAST = {"learning_starts": 50, "target_network_frequency": 100, "batch_size": 8,
        "hidden": (16, 16)}


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def small(method, seeds, seed=0, hyper=None, steps=400):
    hyper = {**FAST, **({"v_hidden": (16,)} if method == "dqn-embodied" else {}),
             **(hyper or {})}
    return ft.FinetuneConfig(task="pickup-grey-box", method=method, seeds=seeds, steps=steps,
                             eval_every=200, eval_episodes=3, seed=seed, hyper=hyper)


def rows_of(path, seed=None):
    with path.open(newline="") as file:
        rows = list(csv.DictReader(file))
    return [r for r in rows if seed is None or r["seed"] == str(seed)]


def batch(n=2, b=6, seed=0):
    """A hand-built batch (test_protocol's), its V_proj table named ``v``."""
    f = fixed_batch(n, b, seed)
    f["v"] = f.pop("v_table")
    return f


# -- the annealed mix ----------------------------------------------------------------------
def test_beta_schedule_reaches_dqns_target_bit_for_bit_at_T():
    f, T = batch(), 1000
    assert annealed(0.5, T, 0) == 0.5 and annealed(0.5, T, 500) == 0.25
    assert annealed(0.5, T, T) == 0.0 and annealed(0.5, T, 5 * T) == 0.0
    assert annealed(0.5, 0, 10 ** 6) == 0.5  # T = 0: constant, as before
    plain = dqn.dqn_target(f["reward"], f["terminated"], f["q_next"], 0.99)
    for t in (T, T + 1, 10 * T):
        got = dqn_embodied.embodied_q_target(f["reward"], f["terminated"], f["q_next"],
                                       f["next_protos"], f["v"].__getitem__, 0.99,
                                       annealed(0.5, T, t))
        assert torch.equal(got, plain)
    before = dqn_embodied.embodied_q_target(f["reward"], f["terminated"], f["q_next"],
                                      f["next_protos"], f["v"].__getitem__, 0.99,
                                      annealed(0.5, T, T - 100))
    assert not torch.equal(before, plain)


def test_v_role_none_is_discount_shrinkage():
    """The control: V_proj's term is 0, so Q bootstraps (1 - beta) max Q alone."""
    f = batch()
    got = dqn_embodied.embodied_q_target(f["reward"], f["terminated"], f["q_next"],
                                   f["next_protos"], lambda k: torch.zeros(k.shape), 0.99, 0.4)
    expect = f["reward"] + 0.99 * (1 - f["terminated"]) * 0.6 * f["q_next"].max(-1).values
    assert torch.allclose(got, expect)


def test_v_role_none_never_reads_the_set(tiny_dataset, tiny_set, tmp_path):
    """The control on another set (another sf, the same vae) learns the same Q bit for bit:
    so its run on the fixed-adversary set is its run on the shipped set, the id aside."""
    from esc_cli.pretrain.embodied_set import BuildSetConfig, build_set
    from esc_cli.pretrain.sf import SFConfig, train_sf

    vae = tiny_set.input_artifact("sf").input_artifact("vae")
    sf, _ = train_sf(SFConfig(steps=10, batch_size=32, hidden=16, head_hidden=8, seed=7,
                              eval_per_domain=20), tiny_dataset.path, vae.path,
                     out=tmp_path / "sf", quiet=True, threads=1)
    other, _ = build_set(BuildSetConfig(k=5, max_iter=3), tiny_dataset.path, sf.path,
                         out=tmp_path / "set", quiet=True)
    control = {"q_target_mix": 0.5, "q_target_mix_steps": 200, "v_role": "none"}
    runs = [ft.finetune(small("dqn-embodied", 2, hyper=control), set_path, out=tmp_path / name,
                        quiet=True, tensorboard=False)[0]
            for name, set_path in (("shipped", tiny_set.path), ("other", other.path))]
    assert runs[0].id != runs[1].id  # the set is in the id
    assert rows_of(runs[0].path / "curves.csv") == rows_of(runs[1].path / "curves.csv")
    assert runs[0].metrics["final_q_loss"] == runs[1].metrics["final_q_loss"]


# -- shaping -----------------------------------------------------------------------------
def test_shaping_terms_telescope_over_a_terminated_episode():
    """sum_t gamma^t F_t over an episode that terminates equals -Phi(x_0)."""
    gen = torch.Generator().manual_seed(1)
    gamma, steps = 0.9, 7
    phi = torch.randn(steps + 1, generator=gen)  # Phi(x_0) ... Phi(x_T)
    terminated = torch.zeros(steps)
    terminated[-1] = 1.0  # the last transition terminates: Phi(x_T) counts as 0
    F = dqn_embodied.shaping_term(terminated, phi[:-1], phi[1:], gamma)  # (T,)
    discounted = (gamma ** torch.arange(steps, dtype=torch.float32) * F).sum()
    assert discounted.item() == pytest.approx(-phi[0].item(), abs=1e-5)


def test_shaping_telescopes_with_n_step_discounts():
    """With n-step transitions (x_t -> x_{t+k}, discount gamma^k) the chain telescopes too."""
    gamma = 0.8
    phi = torch.tensor([0.3, -1.0, 2.0, 0.5])  # x_0, x_3, x_5, x_6 (terminal)
    discount = torch.tensor([gamma ** 3, gamma ** 2, gamma])
    terminated = torch.tensor([0.0, 0.0, 1.0])
    F = dqn_embodied.shaping_term(terminated, phi[:-1], phi[1:], discount)
    starts = torch.tensor([1.0, gamma ** 3, gamma ** 5])  # gamma^t at each start
    assert (starts * F).sum().item() == pytest.approx(-0.3, abs=1e-6)


def test_shaped_targets_by_hand():
    f = batch()
    gen = torch.Generator().manual_seed(3)
    phi, phi_next = torch.randn(2, 6, generator=gen), torch.randn(2, 6, generator=gen)
    y_q = dqn_embodied.shaped_q_target(f["reward"], f["terminated"], f["q_next"], phi, phi_next,
                                       0.9)
    y_v = dqn_embodied.shaped_v_target(f["reward"], f["terminated"], f["q_next"], phi_next, 0.9)
    alive, qmax = 1 - f["terminated"], f["q_next"].max(-1).values
    assert torch.allclose(y_q, f["reward"] + 0.9 * alive * qmax + 0.9 * alive * phi_next - phi,
                          atol=1e-6)
    assert torch.allclose(y_v, f["reward"] + 0.9 * alive * (qmax + phi_next), atol=1e-6)


def test_shaping_run_trains(tiny_set, tmp_path):
    run, _ = ft.finetune(small("dqn-embodied", 2, hyper={"v_role": "shaping"}), tiny_set.path,
                         out=tmp_path / "shaping", quiet=True, tensorboard=False)
    assert run.config["hyper"]["v_role"] == "shaping"
    assert np.isfinite(run.metrics["final_q_loss"]) and np.isfinite(run.metrics["final_v_loss"])


# -- shaping with a potential learned from returns (v_target=return) -----------------------
def test_replay_writes_each_rows_return_to_go_when_its_episode_ends():
    from esc_cli.rl.replay import Replay

    replay = Replay(2, 4, returns=True)
    zeros = np.zeros(2)

    def add(rewards, ended):
        replay.add(obs=zeros, next_obs=zeros, action=zeros, reward=np.array(rewards),
                   terminated=zeros, text=zeros, next_text=zeros, ended=np.array(ended))
        for i in np.flatnonzero(ended):
            replay.close_episode(int(i), 0.5)

    add([1.0, 2.0], [0, 0])
    add([0.0, 2.0], [0, 1])  # seed 1's episode ends: 2 + 0.5 * 2 = 3, then 2
    add([4.0, 8.0], [1, 0])  # seed 0's: 1 + 0.5 * 0 + 0.25 * 4 = 2, 0 + 0.5 * 4 = 2, 4
    known, rtg = replay.data["return_known"], replay.data["return_to_go"]
    assert known[0, :3].tolist() == [1, 1, 1] and rtg[0, :3].tolist() == [2.0, 2.0, 4.0]
    assert known[1, :3].tolist() == [1, 1, 0] and rtg[1, :2].tolist() == [3.0, 2.0]
    add([0.0, 0.0], [0, 0])
    add([0.0, 1.0], [0, 1])  # wraps over row 0: seed 1's episode is rows 2, 3, 0
    assert known[0].tolist() == [0, 1, 1, 0]  # overwritten and open rows are not known
    assert rtg[1, [2, 3, 0]].tolist() == [8.0 + 0.5 * 0 + 0.25 * 1, 0.5, 1.0]


def test_masked_loss_is_each_seeds_mean_over_its_known_rows():
    pred, target = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]), torch.zeros(2, 3)
    mask = torch.tensor([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    target[1] = float("nan")  # junk in rows nobody looks at
    loss = per_seed_loss(pred, target, "mse", mask)
    assert loss.item() == pytest.approx((1 + 9) / 2)
    assert per_seed_loss(pred[:1], target[:1], "mse", torch.ones(1, 3)).item() == \
        pytest.approx(per_seed_loss(pred[:1], target[:1], "mse").item())


def test_return_potential_learns_the_observed_return(tiny_set, tmp_path):
    config = small("dqn-embodied", 2, hyper={"v_role": "shaping", "v_target": "return"})
    spec = resolve_task(config.task)
    runner = Runner(config, spec, make_hyper(config.method, config.hyper),
                       open_pretrained(config.method, tiny_set.path))
    for t in range(120):
        runner.env_step(runner.act(t))
    batch = runner.sample()
    _, y_v = runner.agent.targets(batch)
    assert torch.equal(y_v, batch["return_to_go"])  # no bootstrap: the stored return itself
    assert batch["return_known"].sum() > 0
    run, _ = ft.finetune(config, tiny_set.path, out=tmp_path / "r", quiet=True,
                         tensorboard=False)
    assert run.config["hyper"]["v_target"] == "return"
    assert np.isfinite(run.metrics["final_v_loss"])


# -- the count bonus -----------------------------------------------------------------------
def test_bonus_by_hand():
    hyper = make_hyper("dqn", {"bonus": 1.0, "bonus_steps": 100, "bonus_over": "view",
                               "bonus_scope": "episode"})
    bonus = CountBonus(hyper, [0, 1], None)
    first = bonus.rewards(0, [7, 7])
    assert first.tolist() == pytest.approx([1 / np.sqrt(2)] * 2)  # per seed: both first visits
    second = bonus.rewards(50, [7, 8])  # kappa halved by step 50
    assert second.tolist() == pytest.approx([0.5 / np.sqrt(3), 0.5 / np.sqrt(2)])
    bonus.episode_ended(0)  # episode scope: seed 0 starts counting again, seed 1 does not
    assert bonus.rewards(0, [7, 8]).tolist() == pytest.approx([1 / np.sqrt(2), 1 / np.sqrt(3)])
    assert bonus.rewards(100, [7, 8]).tolist() == [0.0, 0.0]


def test_random_groups_are_per_seed_and_as_many_as_prototypes():
    hyper = make_hyper("dqn", {"bonus": 1.0, "bonus_over": "random"})
    bonus = CountBonus(hyper, [0, 1], 12)
    rng = np.random.default_rng(0)
    views = rng.integers(0, 11, (200, 7, 7, 3), dtype=np.uint8)
    keys0 = [bonus.key(0, v, 0, None, a % 6) for a, v in enumerate(views)]
    keys1 = [bonus.key(1, v, 0, None, a % 6) for a, v in enumerate(views)]
    assert set(keys0) <= set(range(12)) and len(set(keys0)) == 12
    assert keys0 != keys1  # each seed its own partition
    assert keys0 == [bonus.key(0, v, 0, None, a % 6) for a, v in enumerate(views)]


@pytest.mark.parametrize("over", ["view", "random", "prototype"])
def test_counts_are_per_seed(tiny_set, tmp_path, over):
    hyper = {"bonus": 0.5, "bonus_over": over, "bonus_scope": "episode" if over == "view"
             else "run"}
    together, _ = ft.finetune(small("dqn", 2, hyper=hyper), tiny_set.path, out=tmp_path / "two",
                              quiet=True, tensorboard=False)
    alone, _ = ft.finetune(small("dqn", 1, seed=1, hyper=hyper), tiny_set.path,
                           out=tmp_path / "one", quiet=True, tensorboard=False)
    assert rows_of(together.path / "curves.csv", 1) == rows_of(alone.path / "curves.csv")
    if over != "view":
        assert "set" in together.inputs  # counted over the set's prototypes (or as many groups)


def test_evaluation_never_sees_the_bonus(tmp_path):
    """A huge bonus changes what Q learns, never what an evaluation scores: returns stay the
    task's (at most 1 per episode on pickup-grey-box), and a greedy policy's score is the
    same function of its weights with or without the bonus option."""
    run, _ = ft.finetune(small("dqn", 2, hyper={"bonus": 100.0, "bonus_over": "view"}),
                         out=tmp_path / "bonus", quiet=True, tensorboard=False)
    returns = [float(r["mean_return"]) for r in rows_of(run.path / "curves.csv")]
    assert max(returns) <= 1.0
    config = small("dqn", 2, hyper={"bonus": 100.0, "bonus_over": "view"})
    spec = resolve_task(config.task)
    with_bonus = Runner(config, spec, make_hyper("dqn", config.hyper), Pretrained())
    plain_config = small("dqn", 2)
    plain = Runner(plain_config, spec, make_hyper("dqn", plain_config.hyper),
                      Pretrained())
    plain.agent.q.load_state_dict(with_bonus.agent.q.state_dict())
    for round_ in range(2):
        a, b = with_bonus.evaluate(round_, 0.0), plain.evaluate(round_, 0.0)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_training_reward_holds_the_bonus(tmp_path):
    config = small("dqn", 1, hyper={"bonus": 2.0, "bonus_over": "view"})
    runner = Runner(config, resolve_task(config.task), make_hyper("dqn", config.hyper),
                       Pretrained())
    for t in range(30):
        runner.env_step(runner.act(t))
        runner.step = t + 1
    stored = runner.replay.data["reward"][0, :30]
    assert (stored > 0).all() and stored.max() <= 2.0 / np.sqrt(2) + 1.0
    assert runner.episode_return.max() <= 1.0  # the logged return is the task's


# -- bad input -----------------------------------------------------------------------------
BASE = ["finetune", "--task", "pickup-grey-box", "--steps", "200", "--eval-every", "100",
        "--eval-episodes", "2", "--no-tensorboard"]


@pytest.mark.parametrize("args,text", [
    (["--method", "dqn", "--hp", "v_role=shaping"], "v_role"),
    (["--method", "dqn", "--hp", "v_target=return"], "v_target"),
    (["--method", "dqn", "--hp", "q_target_mix_steps=100"], "q_target_mix_steps"),
    (["--method", "dqn", "--hp", "bonus=-1"], "bonus=-1"),
    (["--method", "dqn", "--hp", "bonus=1", "--hp", "bonus_steps=-5"], "bonus_steps=-5"),
    (["--method", "dqn", "--hp", "bonus=1", "--hp", "bonus_over=pixels"], "bonus_over=pixels"),
    (["--method", "dqn", "--hp", "bonus=1", "--hp", "bonus_scope=life"], "bonus_scope=life"),
    (["--method", "dqn", "--hp", "bonus=1", "--hp", "bonus_over=prototype"], "needs --set"),
    (["--method", "dqn", "--hp", "bonus=1", "--hp", "bonus_over=random"], "needs --set"),
])
def test_bad_variant_input_is_one_line_exit_2_nothing_written(tmp_path, args, text):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, [*BASE, *args, "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert text in result.output and len(result.output.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("hp,text", [
    (["v_target=return"], "add --hp v_role=shaping"),
    (["v_role=shaping", "v_target=mc"], "v_target=mc"),
])
def test_bad_v_target_is_one_line_exit_2_nothing_written(tiny_set, tmp_path, hp, text):
    args = [a for h in hp for a in ("--hp", h)]
    result = CliRunner().invoke(app, [*BASE, "--method", "dqn-embodied", "--set",
                                      str(tiny_set.path), *args, "--out", str(tmp_path / "r")])
    assert result.exit_code == 2 and text in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "r").exists()


def test_negative_T_on_dqn_embodied_is_refused(tiny_set, tmp_path):
    result = CliRunner().invoke(app, [*BASE, "--method", "dqn-embodied", "--set",
                                      str(tiny_set.path), "--hp", "q_target_mix_steps=-1",
                                      "--out", str(tmp_path / "r")])
    assert result.exit_code == 2 and "q_target_mix_steps=-1" in result.output
    assert not (tmp_path / "r").exists()


def test_variants_are_labelled_ours(tiny_set, tmp_path):
    from esc_cli.analysis.report import is_ours, load_runs

    mix, _ = ft.finetune(small("dqn-embodied", 1, hyper={"q_target_mix": 0.5,
                                                         "q_target_mix_steps": 200}),
                         tiny_set.path, out=tmp_path / "mix", quiet=True, tensorboard=False)
    _, methods = load_runs([mix.path])
    (label,) = methods
    assert label == "dqn-embodied[q_target_mix=0.5,q_target_mix_steps=200]" and is_ours(label)


def test_e3b_is_the_fields_and_a_count_bonus_ours():
    from esc_cli.analysis.report import is_ours

    assert not is_ours("dqn[bonus=0.01,bonus_over=e3b-vae,e3b_norm=true]")
    assert is_ours("dqn[bonus=0.01,bonus_over=view]") and is_ours("dqn[bonus=0.01]")
    assert is_ours("dqn[bonus=0.01,bonus_over=e3b-vae,bonus_steps=1000]")  # our schedule
