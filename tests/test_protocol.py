"""The protocol's options: n-step returns, Double DQN, Huber and clipping, one-hot views,
several evaluation epsilons, ``random`` as a method, ``--protocol``, and their bad input."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX
from minigrid.wrappers import OneHotPartialObsWrapper
from typer.testing import CliRunner

from esc_cli.base.artifacts import artifact_id
from esc_cli.base.device import torch_threads
from esc_cli.cli import app
from esc_cli.downstream import finetune as ft
from esc_cli.downstream.pretrained import Pretrained
from esc_cli.downstream.protocol import DEFAULT_PROTOCOL
from esc_cli.downstream.runner import Runner
from esc_cli.envs import make_minigrid_env, resolve_task
from esc_cli.methods import dqn, dqn_embodied
from esc_cli.methods.core import hyper_config
from esc_cli.methods.registry import make_hyper
from esc_cli.rl import encodings, qnets
from esc_cli.rl.replay import Replay

ROOT = Path(__file__).resolve().parents[1]
FAST = {"learning_starts": 50, "target_network_frequency": 100, "batch_size": 8,
        "hidden": (16, 16)}


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def small(method: str, seeds: int, seed: int = 0, steps: int = 400, hyper=None, **kw):
    hyper = {**FAST, **({"v_hidden": (16,)} if method == "dqn-embodied" else {}),
             **(hyper or {})}
    return ft.FinetuneConfig(task=kw.pop("task", "pickup-grey-box"), method=method,
                             seeds=seeds, steps=steps, eval_every=200, eval_episodes=3,
                             seed=seed, hyper=hyper if method != "random" else {}, **kw)


def read_rows(path: Path) -> list[dict]:
    with path.open(newline="") as file:
        return list(csv.DictReader(file))


# -- the defaults are today's, bit for bit ------------------------------------------------
def fixed_batch(n=3, b=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return {"reward": torch.rand(n, b, generator=gen),
            "terminated": (torch.rand(n, b, generator=gen) < 0.3).float(),
            "q_next": torch.randn(n, b, 6, generator=gen),
            "next_protos": torch.randint(0, 4, (n, b, 6), generator=gen),
            "v_table": torch.randn(4, generator=gen)}


def test_default_targets_are_todays_bit_for_bit():
    """With the defaults (1-step, no Double DQN) the targets are the formulas as they were
    before the options existed, written out here, to the last bit."""
    f, gamma = fixed_batch(), 0.99
    today_dqn = f["reward"] + gamma * (1.0 - f["terminated"]) * f["q_next"].max(dim=-1).values
    assert torch.equal(dqn.dqn_target(f["reward"], f["terminated"], f["q_next"], gamma),
                       today_dqn)
    best = f["q_next"].argmax(dim=-1, keepdim=True)
    v_next = f["v_table"][f["next_protos"].gather(-1, best).squeeze(-1)]
    for mix in (1.0, 0.5):
        bootstrap = v_next if mix == 1.0 else (
            mix * v_next + (1.0 - mix) * f["q_next"].max(dim=-1).values)
        today = f["reward"] + gamma * (1.0 - f["terminated"]) * bootstrap
        got = dqn_embodied.embodied_q_target(f["reward"], f["terminated"], f["q_next"],
                                       f["next_protos"], f["v_table"].__getitem__, gamma, mix)
        assert torch.equal(got, today)
    assert torch.equal(dqn_embodied.embodied_v_target(f["reward"], f["terminated"], f["q_next"],
                                                gamma), today_dqn)


def test_default_update_is_todays_on_a_fixed_batch(tmp_path):
    """One Agent update with the default options changes the weights exactly as the
    pre-option update did (MSE, no clipping, target-net argmax)."""
    config = small("dqn", seeds=2)
    spec = resolve_task(config.task)
    runner = Runner(config, spec, make_hyper("dqn", config.hyper), Pretrained())
    for t in range(60):
        runner.env_step(runner.act(t))
    torch.manual_seed(0)
    batch = runner.sample()
    assert "discount" not in batch  # one-step: gamma itself, as before
    agent = runner.agent
    q_before = {k: v.clone() for k, v in agent.q.state_dict().items()}
    opt_state = {k: v for k, v in agent.q_opt.state_dict().items()}
    agent.update(batch)
    got = {k: v.clone() for k, v in agent.q.state_dict().items()}
    # today's update, by hand, from the same start
    agent.q.load_state_dict(q_before)
    agent.q_opt.load_state_dict(opt_state)
    with torch.no_grad():
        q_next = agent.q_target(batch["next_input"])
        y = batch["reward"] + 0.99 * (1.0 - batch["terminated"]) * q_next.max(-1).values
    q_taken = agent.q(batch["input"]).gather(-1, batch["action"][..., None]).squeeze(-1)
    loss = (q_taken - y).square().mean(dim=1).sum()
    agent.q_opt.zero_grad()
    loss.backward()
    agent.q_opt.step()
    for k, v in agent.q.state_dict().items():
        assert torch.equal(v, got[k]), k


def test_new_options_at_default_keep_every_kept_runs_id():
    """The options are left out of the config at their defaults, so a run made before them
    (a kept run of the paper verdict) resolves to the same config, hence the same id."""
    for path in sorted((ROOT / "results/paper-verdict/runs").glob("*/*/manifest.json")):
        manifest = json.loads(path.read_text())
        c = manifest["config"]
        hyper = make_hyper(c["method"], dict(c.get("hyper", {})))  # random has none
        assert json.loads(json.dumps(hyper_config(hyper))) == c.get("hyper", {}), path
        params = c["task_params"]
        config = ft.FinetuneConfig(
            task=c["task"], method=c["method"], seeds=c["seeds"], steps=c["steps"],
            eval_every=c["eval_every"], eval_episodes=c["eval_episodes"], seed=c["seed"],
            room_size=params["size"], boxes=params["boxes"], max_episode_steps=params[
                "max_steps"], hyper=c.get("hyper", {}), precision=c.get("precision", "fp32"),
            eval_epsilon=c.get("eval_epsilon", 0.0))
        spec = resolve_task(config.task, config.room_size, config.boxes,
                            config.max_episode_steps)
        resolved = ft.run_config(config, spec, hyper)
        inputs = {k: ref["id"] for k, ref in manifest["inputs"].items()}
        assert artifact_id("run", resolved, inputs) == manifest["id"], path


# -- n-step returns --------------------------------------------------------------------------
def hand_replay(rewards, ended, terminated, capacity=None):
    """One seed's buffer from hand-built steps; next_obs of step t is 100 + t."""
    replay = Replay(1, capacity or len(rewards))
    for t, (r, e, term) in enumerate(zip(rewards, ended, terminated, strict=True)):
        replay.add(obs=[t], next_obs=[100 + t], action=[t % 6], reward=[r],
                   terminated=[term], text=[0], next_text=[t], ended=[e])
    return replay


def test_n_step_sum_across_a_termination_and_a_time_out():
    g = 0.9
    # steps: 0 1 2 | 3 (terminates) | 4 5 (times out) | 6 7
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    ended = [0, 0, 0, 1, 0, 1, 0, 0]
    terminated = [0, 0, 0, 1, 0, 0, 0, 0]
    replay = hand_replay(rewards, ended, terminated)
    out = replay.sample_n_step(torch.tensor([[0, 2, 3, 4, 6, 7]]), 3, g)
    expect_reward = [1 + g * 2 + g * g * 3,  # three whole steps, bootstrap from x_3
                     3 + g * 4,  # cut at the termination: no step after it
                     4.0,  # the terminating step alone
                     5 + g * 6,  # cut at the time-out
                     7 + g * 8,  # cut at the newest step stored
                     8.0]
    assert out["reward"][0].tolist() == pytest.approx(expect_reward, abs=1e-6)
    assert out["discount"][0].tolist() == pytest.approx([g ** 3, g ** 2, g, g ** 2, g ** 2, g])
    assert out["next_obs"][0].tolist() == [102, 103, 103, 105, 107, 107]  # x_{t+k}
    # a termination does not bootstrap; a time-out does (terminated 0 at its last step)
    assert out["terminated"][0].tolist() == [0, 1, 1, 0, 0, 0]
    assert out["obs"][0].tolist() == [0, 2, 3, 4, 6, 7] and out["action"][0].tolist() == [
        0, 2, 3, 4, 0, 1]


def test_n_step_wraps_around_a_full_buffer():
    """In a full ring the window runs past the end of the array to the start, and stops at
    the newest step (the one before the write position)."""
    replay = hand_replay([1.0] * 7, [0] * 7, [0] * 7, capacity=5)  # steps 2..6 kept
    # rows: 0 holds step 5, 1 step 6 (newest), 2 step 2, 3 step 3, 4 step 4
    out = replay.sample_n_step(torch.tensor([[4, 3, 1]]), 3, 0.5)
    assert out["reward"][0].tolist() == pytest.approx([1.75, 1.75, 1.0])
    assert out["next_obs"][0].tolist() == [106, 105, 106]


def test_n_step_one_is_the_one_step_sample():
    replay = hand_replay([1.0, 2.0, 3.0], [0, 1, 0], [0, 1, 0])
    rows = torch.tensor([[0, 1, 2]])
    one, n1 = replay.sample(rows), replay.sample_n_step(rows, 1, 0.99)
    for k in one:
        assert torch.equal(one[k], n1[k]), k
    assert n1["discount"][0].tolist() == pytest.approx([0.99] * 3)


def test_embodied_targets_share_the_n_step_sum():
    """Both of Algorithm 2's targets take the same n-step reward and gamma^k, and bootstrap
    from x_{t+k}."""
    f = fixed_batch()
    discount = torch.full(f["reward"].shape, 0.9 ** 3)
    y_q = dqn_embodied.embodied_q_target(f["reward"], f["terminated"], f["q_next"],
                                         f["next_protos"], f["v_table"].__getitem__, discount)
    y_v = dqn_embodied.embodied_v_target(f["reward"], f["terminated"], f["q_next"], discount)
    best = f["q_next"].argmax(-1, keepdim=True)
    v_next = f["v_table"][f["next_protos"].gather(-1, best).squeeze(-1)]
    alive = 1.0 - f["terminated"]
    assert torch.allclose(y_q, f["reward"] + discount * alive * v_next)
    assert torch.allclose(y_v, f["reward"] + discount * alive * f["q_next"].max(-1).values)


# -- Double DQN, Huber, clipping -------------------------------------------------------------
def test_double_dqn_takes_the_online_argmax():
    reward, terminated = torch.zeros(1, 2), torch.zeros(1, 2)
    q_target_next = torch.tensor([[[0.0, 5.0, 1.0, 0, 0, 0], [2.0, 0, 0, 0, 0, 3.0]]])
    q_online_next = torch.tensor([[[0.0, 1.0, 9.0, 0, 0, 0], [7.0, 0, 0, 0, 0, 1.0]]])
    best = q_online_next.argmax(-1, keepdim=True)  # actions 2 and 0
    y = dqn.dqn_target(reward, terminated, q_target_next, 1.0, best)
    assert y.tolist() == [[1.0, 2.0]]  # the target net's values at the online argmax
    assert dqn.dqn_target(reward, terminated, q_target_next, 1.0).tolist() == [[5.0, 3.0]]


def test_double_agent_uses_its_online_net():
    config = small("dqn", seeds=1, hyper={"double": True})
    spec = resolve_task(config.task)
    runner = Runner(config, spec, make_hyper("dqn", config.hyper), Pretrained())
    for t in range(60):
        runner.env_step(runner.act(t))
    batch = runner.sample()
    agent = runner.agent
    with torch.no_grad():
        y, _ = agent.targets(batch)
        best = agent.q(batch["next_input"]).argmax(-1, keepdim=True)
        value = agent.q_target(batch["next_input"]).gather(-1, best).squeeze(-1)
    assert torch.equal(y, batch["reward"] + 0.99 * (1 - batch["terminated"]) * value)


def test_per_seed_clipping_touches_each_seed_alone():
    weight = torch.nn.Parameter(torch.zeros(2, 3, 1))
    weight.grad = torch.tensor([[[3.0], [4.0], [0.0]], [[0.3], [0.4], [0.0]]])  # norms 5, 0.5
    qnets.clip_grad_norm_per_seed([weight], 1.0)
    assert weight.grad[0].flatten().tolist() == pytest.approx([0.6, 0.8, 0.0], abs=1e-6)
    assert weight.grad[1].flatten().tolist() == pytest.approx([0.3, 0.4, 0.0])  # untouched


def test_huber_loss_per_seed():
    from esc_cli.rl.qnets import per_seed_loss

    pred, target = torch.tensor([[0.0, 0.0], [0.0, 0.0]]), torch.tensor([[0.5, 3.0], [1.0, 0]])
    # seed 0: (0.125 + 2.5) / 2, seed 1: (0.5 + 0) / 2
    assert per_seed_loss(pred, target, "huber").item() == pytest.approx(1.3125 + 0.25)


def test_options_keep_seeds_independent(tmp_path):
    """n-step, Double DQN, Huber with clipping and one-hot views: a seed's curve is the same
    alone or among others."""
    hyper = {"n_step": 3, "double": True, "loss": "huber", "max_grad_norm": 1.0,
             "obs_encoding": "onehot"}
    together, _ = ft.finetune(small("dqn", seeds=2, hyper=hyper), out=tmp_path / "two",
                              quiet=True, tensorboard=False)
    alone, _ = ft.finetune(small("dqn", seeds=1, seed=1, hyper=hyper), out=tmp_path / "one",
                           quiet=True, tensorboard=False)
    two = [r for r in read_rows(together.path / "curves.csv") if r["seed"] == "1"]
    assert two == read_rows(alone.path / "curves.csv")


# -- one-hot views -----------------------------------------------------------------------------
def test_onehot_equals_minigrids_wrapper_on_real_views():
    for name in ("pickup-grey-box", "put-near", "goal"):
        env = make_minigrid_env(resolve_task(name))
        wrapped = OneHotPartialObsWrapper(env)
        rng = np.random.default_rng(0)
        obs, _ = wrapped.reset(seed=3)
        for _ in range(40):
            raw = env.gen_obs()["image"]
            ours = encodings.onehot_views(torch.from_numpy(raw))
            theirs = wrapped.observation(env.gen_obs())["image"]
            assert torch.equal(ours, torch.from_numpy(theirs.astype(np.float32)).flatten())
            wrapped.step(int(rng.integers(0, 6)))


def test_scaled_views_are_cell_values_over_their_channel_max():
    env = make_minigrid_env(resolve_task("put-near"))
    env.reset(seed=3)
    raw = env.gen_obs()["image"]  # (7, 7, 3): object, colour, state
    scaled = encodings.encode_views(torch.from_numpy(raw), "scaled").view(7, 7, 3)
    for channel, table in enumerate((OBJECT_TO_IDX, COLOR_TO_IDX, STATE_TO_IDX)):
        top = max(table.values())
        expected = torch.from_numpy(raw[..., channel].astype(np.float32)) / top
        assert torch.allclose(scaled[..., channel], expected)
    assert 0.0 <= scaled.min() and scaled.max() <= 1.0
    assert encodings.encode_views(torch.from_numpy(raw), "raw").shape == (147,)


# -- several evaluation epsilons, and random -------------------------------------------------
def test_two_epsilons_in_one_run_equal_two_runs(tmp_path):
    both, _ = ft.finetune(small("dqn", seeds=2, eval_epsilon=(0.0, 0.5)), out=tmp_path / "b",
                          quiet=True, tensorboard=False)
    greedy, _ = ft.finetune(small("dqn", seeds=2), out=tmp_path / "g", quiet=True,
                            tensorboard=False)
    half, _ = ft.finetune(small("dqn", seeds=2, eval_epsilon=0.5), out=tmp_path / "h",
                          quiet=True, tensorboard=False)
    assert both.config["eval_epsilon"] == [0.0, 0.5]
    assert read_rows(both.path / "curves.csv") == read_rows(greedy.path / "curves.csv")
    assert read_rows(both.path / "curves-eps0.5.csv") == read_rows(half.path / "curves.csv")
    assert "final_success_mean_eps0.5" in both.metrics
    assert len({both.id, greedy.id, half.id}) == 3  # scored differently: ids apart


def test_random_is_the_same_alone_or_together(tmp_path):
    together, _ = ft.finetune(small("random", seeds=3), out=tmp_path / "three", quiet=True)
    alone, _ = ft.finetune(small("random", seeds=1, seed=2), out=tmp_path / "one", quiet=True)
    rows = read_rows(together.path / "curves.csv")
    assert [r for r in rows if r["seed"] == "2"] == read_rows(alone.path / "curves.csv")
    assert {r["step"] for r in rows} == {"200", "400"}
    assert not (together.path / "model.safetensors").exists()
    assert together.config["method"] == "random" and "hyper" not in together.config
    success = [float(r["success_rate"]) for r in rows]
    assert 0.0 <= min(success) and max(success) <= 1.0


def test_random_run_verifies_and_evaluates(tmp_path):
    run, _ = ft.finetune(small("random", seeds=2), out=tmp_path / "random", quiet=True)
    cli = CliRunner()
    assert cli.invoke(app, ["verify", str(run.path)]).exit_code == 0
    result = cli.invoke(app, ["eval", "--runs", str(run.path), "--out", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output


# -- the CLI: --protocol and bad input --------------------------------------------------------
BASE = ["finetune", "--task", "pickup-grey-box", "--method", "dqn", "--steps", "200",
        "--eval-every", "100", "--eval-episodes", "2", "--no-tensorboard"]


@pytest.mark.parametrize("args,text", [
    (["--hp", "n_step=0"], "n_step=0"),
    (["--hp", "loss=l1"], "loss=l1"),
    (["--hp", "obs_encoding=rgb"], "obs_encoding=rgb"),
    (["--hp", "double=maybe"], "double=maybe"),
    (["--hp", "max_grad_norm=-1"], "max_grad_norm=-1"),
    (["--protocol", "nope"], "--protocol nope"),
    (["--hp", "hidden="], "hidden"),
    (["--hp", "hidden=128,0"], "hidden sizes"),
    (["--hp", "train_frequency=0"], "train_frequency=0"),
    (["--hp", "target_network_frequency=0"], "target_network_frequency=0"),
    (["--hp", "buffer_size=32", "--hp", "batch_size=64"], "buffer_size=32"),
    (["--hp", "exploration_fraction=0"], "exploration_fraction=0"),
    (["--hp", "exploration_fraction=1.5"], "exploration_fraction=1.5"),
    (["--hp", "obs_encoding=bits"], "obs_encoding=bits"),
    (["--eval-epsilon", "1.5"], "--eval-epsilon 1.5"),
    (["--eval-epsilon", "0,x"], "--eval-epsilon 0,x"),
    (["--eval-epsilon", "0.05,0.05"], "each epsilon once"),
])
def test_bad_protocol_input_is_one_line_exit_2_nothing_written(tmp_path, args, text):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, [*BASE, *args, "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert text in result.output and len(result.output.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.iterdir())


def test_no_protocol_named_is_the_default_field_and_paper_stays_apart(tmp_path):
    cli = CliRunner()
    plain = cli.invoke(app, [*BASE, "--out", str(tmp_path / "a"), "--json"])
    field = cli.invoke(app, [*BASE, "--protocol", "field", "--out", str(tmp_path / "b"),
                             "--json"])
    paper = cli.invoke(app, [*BASE, "--protocol", "paper", "--out", str(tmp_path / "c"),
                             "--json"])
    assert plain.exit_code == field.exit_code == paper.exit_code == 0, paper.output
    a, b, c = (json.loads((tmp_path / name / "manifest.json").read_text()) for name in "abc")
    assert DEFAULT_PROTOCOL == "field"
    assert a["id"] == b["id"] and a["runtime"]["protocol"] == "field"
    assert c["id"] != a["id"] and c["runtime"]["protocol"] == "paper"
    assert "eval_epsilon" not in c["config"]  # paper: greedy, the ids runs had before


def test_protocol_field_is_its_options_given_one_by_one(tmp_path):
    cli = CliRunner()
    named = cli.invoke(app, [*BASE, "--protocol", "field", "--out", str(tmp_path / "a")])
    spelled = cli.invoke(app, [*BASE, "--eval-epsilon", "0.05", "--hp", "n_step=3", "--hp",
                               "double=true", "--out", str(tmp_path / "b")])
    assert named.exit_code == 0 and spelled.exit_code == 0, named.output
    a = json.loads((tmp_path / "a/manifest.json").read_text())
    b = json.loads((tmp_path / "b/manifest.json").read_text())
    assert a["id"] == b["id"] and a["runtime"]["protocol"] == "field"  # the id: the values
    assert a["config"]["eval_epsilon"] == 0.05
    assert a["config"]["hyper"]["n_step"] == 3 and a["config"]["hyper"]["double"] is True
    # an option given explicitly wins over the protocol's
    one_step = cli.invoke(app, [*BASE, "--protocol", "field", "--hp", "n_step=1", "--out",
                                str(tmp_path / "c")])
    assert one_step.exit_code == 0, one_step.output
    c = json.loads((tmp_path / "c/manifest.json").read_text())
    assert "n_step" not in c["config"]["hyper"]  # at its default: left out of the config
    assert c["config"]["hyper"]["double"] is True


def test_protocol_tuned_is_field_plus_the_baseline_screens_changes(tmp_path):
    cli = CliRunner()
    named = cli.invoke(app, [*BASE, "--protocol", "tuned", "--out", str(tmp_path / "a")])
    spelled = cli.invoke(app, [*BASE, "--protocol", "field", "--hp", "train_frequency=4",
                               "--out", str(tmp_path / "b")])
    assert named.exit_code == 0 and spelled.exit_code == 0, named.output
    a = json.loads((tmp_path / "a/manifest.json").read_text())
    b = json.loads((tmp_path / "b/manifest.json").read_text())
    assert a["id"] == b["id"] and a["runtime"]["protocol"] == "tuned"
    hyper = a["config"]["hyper"]
    assert (hyper["n_step"], hyper["double"], hyper["train_frequency"]) == (3, True, 4)
    assert hyper["target_network_frequency"] == 1000  # field's, unchanged


def test_random_with_a_set_says_it_ignores_it(tmp_path, tiny_set):
    result = CliRunner().invoke(app, ["finetune", "--task", "pickup-grey-box", "--method",
                                      "random", "--set", str(tiny_set.path), "--steps", "100",
                                      "--eval-every", "100", "--eval-episodes", "2",
                                      "--out", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    notes = [line for line in result.output.splitlines() if "ignores --set" in line]
    assert len(notes) == 1
    manifest = json.loads((tmp_path / "r/manifest.json").read_text())
    assert manifest["inputs"] == {}


# -- eval: random as a row, vs_random, the floor, --eval-epsilon -----------------------------
def test_eval_judges_every_method_against_random(tmp_path):
    import subprocess
    import sys

    dqn, _ = ft.finetune(small("dqn", seeds=3, eval_epsilon=(0.0, 0.5)), out=tmp_path / "dqn",
                         quiet=True, tensorboard=False)
    rnd, _ = ft.finetune(small("random", seeds=3), out=tmp_path / "random", quiet=True)
    kept = tmp_path / "kept-dqn"
    subprocess.run([sys.executable, str(ROOT / "examples/keep_curves.py"), str(dqn.path),
                    str(kept)], check=True, capture_output=True)
    assert (kept / "curves-eps0.5.csv").is_file()
    cli = CliRunner()
    result = cli.invoke(app, ["eval", "--runs", str(kept), str(rnd.path), "--eval-epsilon",
                              "0.5", "--min-seeds", "2", "--out", str(tmp_path / "report")])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "report/summary.json").read_text())
    assert summary["eval_epsilon"] == 0.5 and set(summary["methods"]) == {"dqn", "random"}
    assert summary["methods"]["dqn"]["vs_random"] in ("ahead", "behind", "not distinguishable")
    assert summary["on_the_floor"] == (summary["methods"]["dqn"]["vs_random"] != "ahead")
    assert "Against the uniform random policy" in result.output
    half = [float(r["success_rate"]) for r in read_rows(dqn.path / "curves-eps0.5.csv")]
    assert summary["methods"]["dqn"]["final_success"] == pytest.approx(np.mean(half[-3:]))
    # a run that was never scored at the epsilon asked for is refused in one line
    refused = cli.invoke(app, ["eval", "--runs", str(kept), "--eval-epsilon", "0.3",
                               "--out", str(tmp_path / "no")])
    assert refused.exit_code == 2 and "not at 0.3" in refused.output
    assert not (tmp_path / "no").exists()


def test_protocol_options_label_runs_apart_unless_shared(tmp_path):
    from esc_cli.analysis.report import load_runs

    plain, _ = ft.finetune(small("dqn", seeds=1), out=tmp_path / "a", quiet=True,
                           tensorboard=False)
    three, _ = ft.finetune(small("dqn", seeds=1, hyper={"n_step": 3}), out=tmp_path / "b",
                           quiet=True, tensorboard=False)
    _, methods = load_runs([plain.path, three.path])
    assert set(methods) == {"dqn", "dqn[n_step=3]"}
    rnd, _ = ft.finetune(small("random", seeds=1), out=tmp_path / "r", quiet=True)
    _, methods = load_runs([three.path, rnd.path])  # shared by every learner: not a label
    assert set(methods) == {"dqn", "random"}


def test_the_screens_rule_picks_options_helpful_somewhere_and_harmful_nowhere(tmp_path):
    """examples/protocol_choice.py on a hand-built study.json: helpful = ahead of `paper` on
    final success or AUC; harmful = behind on either; a missing row is not screened."""
    def arm(final, auc):
        return {"vs_dqn": final, "auc_vs_dqn": auc}

    nd = "not distinguishable"
    study = {"tasks": {
        "a": {"arms": {"paper": {}, "random": {}, "good": arm(nd, "ahead"),
                       "mixed": arm("ahead", nd), "flat": arm(nd, nd)}, "missing": ["late"]},
        "b": {"arms": {"paper": {}, "good": arm(nd, nd), "mixed": arm(nd, "behind"),
                       "flat": arm(nd, nd), "late": arm("ahead", "ahead"),
                       "combined_x": {**arm("ahead", "ahead"), "vs_random": "ahead"}},
              "missing": []}}}
    file = tmp_path / "study.json"
    file.write_text(json.dumps(study))
    out = subprocess.run([sys.executable, str(ROOT / "examples/protocol_choice.py"), str(file)],
                         capture_output=True, text=True, check=True).stdout
    assert "candidate so far: eps 0.05 + good + late\n" in out  # mixed is harmful on b
    assert "| `mixed` | helpful (final ahead, AUC not distinguishable) | harmful" in out
    assert "| `late` | not screened yet | helpful" in out
    assert "not screened on every task yet: late" in out
    assert "combined_x" not in out.split("candidate so far")[0]  # not an option
    assert ("combination `combined_x`: a: not run yet; b: final ahead, AUC ahead against "
            "paper; ahead against random") in out


def test_the_screens_rule_judges_a_combination_against_the_best_one_change_row(tmp_path):
    """Step 3 with --runs: the combination (two shards, pooled) against the one-change row
    with the highest final success, from the kept runs' per-seed curves."""
    from test_eval import make_run

    runs = tmp_path / "runs"
    eps = {"eval_epsilon": 0.05}
    finals = [0.40, 0.42, 0.44, 0.46, 0.48, 0.50, 0.52, 0.54]  # 8 seeds of the best row
    make_run(runs / "t", "dqn", [[0.1, 0.2, 0.3, f] for f in finals], name="n_step3",
             extra_config=eps)
    make_run(runs / "t", "dqn", [[0.0, 0.0, 0.1, f - 0.3] for f in finals], name="flat",
             extra_config=eps)
    for first in (0, 4):  # the combination in two shards of 4 seeds, far ahead
        make_run(runs / "t" / "combined_x", "dqn",
                 [[0.5, 0.7, 0.9, 0.9 + f / 10] for f in finals[first:first + 4]],
                 first_seed=first, name=f"seeds-{first}-{first + 3}", extra_config=eps)
    arm = {"vs_dqn": "ahead", "auc_vs_dqn": "ahead", "vs_random": "ahead"}
    study = {"tasks": {"t": {"arms": {"paper": {}, "n_step3": {**arm, "final_success": 0.47},
                                      "flat": {**arm, "final_success": 0.17},
                                      "combined_x": arm}, "missing": []}}}
    file = tmp_path / "study.json"
    file.write_text(json.dumps(study))
    out = subprocess.run([sys.executable, str(ROOT / "examples/protocol_choice.py"), str(file),
                          "--runs", str(runs)], capture_output=True, text=True, check=True).stdout
    assert ("  t: against the best one-change row `n_step3` (0.470): final ahead, AUC ahead"
            in out)
    bad = subprocess.run([sys.executable, str(ROOT / "examples/protocol_choice.py"), str(file),
                          "--runs", str(tmp_path / "nope")], capture_output=True, text=True)
    assert bad.returncode == 2 and "--runs" in bad.stderr and "no such directory" in bad.stderr
