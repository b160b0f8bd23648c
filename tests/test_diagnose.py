"""esc diagnose: on real smoke-sized pieces, and on hand-built sets whose answer is known."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from esc_cli.analysis import diagnose as dg
from esc_cli.analysis import offline
from esc_cli.base.artifacts import open_artifact
from esc_cli.base.device import torch_threads
from esc_cli.base.writer import ArtifactWriter
from esc_cli.cli import app
from esc_cli.envs import resolve_task
from esc_cli.pretrain.embodied_set import SET_FILE
from esc_cli.pretrain.projection import Projection
from esc_cli.pretrain.sf import load_sf
from esc_cli.rl.tables import ViewTable, sf_projector

SMALL = {"episodes": 20, "replay_episodes": 40, "max_episode_steps": 30}
METRICS = ("pairs", "views", "prototypes_hit", "k", "pairs_per_prototype_median",
           "pairs_per_prototype_max", "distance_median_task", "distance_median_pretrain",
           "value_r2_prototype", "value_r2_pair", "offline_success_embodied",
           "offline_success_q", "offline_success_random_groups", "offline_success_identity",
           "random_policy_success")


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def config(**kw) -> dg.DiagnoseConfig:
    return dg.DiagnoseConfig(task="put-near", **{**SMALL, **kw})


def invoke(*args):
    return CliRunner().invoke(app, ["diagnose", *map(str, args)])


def scored(metrics: dict) -> dict:
    return {k: metrics[k] for k in METRICS}


# -- the stage on real pieces ----------------------------------------------------------------
def test_cli_writes_a_diagnosis_of_a_real_set(tiny_set, tmp_path):
    out = tmp_path / "diagnosis"
    result = invoke("--set", tiny_set.path, "--task", "put-near", "--episodes", 20,
                    "--replay-episodes", 40, "--max-episode-steps", 30, "--out", out, "--json")
    assert result.exit_code == 0, result.output
    manifest = json.loads(result.stdout)
    assert manifest["kind"] == "diagnosis"
    assert set(manifest["inputs"]) == {"set", "sf", "vae"}
    assert manifest["inputs"]["set"]["id"] == tiny_set.id
    saved = json.loads((out / dg.RESULT_FILE).read_text())
    m = saved["metrics"]
    assert set(METRICS) <= set(m)
    assert m["k"] == 12 and 1 <= m["prototypes_hit"] <= 12
    assert m["pairs"] >= m["views"] >= 1
    assert 0 <= m["value_r2_prototype"] <= m["value_r2_pair"] + 1e-9 <= 1 + 1e-9
    assert all(0 <= m[f"offline_success_{p}"] <= 1 for p in dg.POLICIES)
    assert m["distance_median_pretrain"] is not None  # the set's dataset is there
    assert m["converged"]["q"]
    report = (out / dg.REPORT_FILE).read_text()
    assert "offline_success_embodied" in report and saved["verdict"] in report
    again = invoke("--set", tiny_set.path, "--task", "put-near", "--episodes", 20,
                   "--replay-episodes", 40, "--max-episode-steps", 30, "--out", out)
    assert again.exit_code == 0 and "skipped" in again.output


def test_same_seed_same_numbers_other_seed_other_replay(tiny_set, tmp_path):
    first, _ = dg.diagnose(config(), tiny_set.path, out=tmp_path / "a", quiet=True)
    second, _ = dg.diagnose(config(), tiny_set.path, out=tmp_path / "b", quiet=True)
    assert first.id == second.id and scored(first.metrics) == scored(second.metrics)
    other, _ = dg.diagnose(config(seed=1), tiny_set.path, out=tmp_path / "c", quiet=True)
    assert other.id != first.id and other.metrics["pairs"] != first.metrics["pairs"]


# -- hand-built sets with a known answer ---------------------------------------------------
def replay_views(set_art, cfg: dg.DiagnoseConfig):
    """The replay diagnose will collect, with psi of every (view, action) in it."""
    sf = load_sf(set_art.input_artifact("sf"))
    projection = Projection(torch.zeros(1, sf.latent_dim))
    views = ViewTable({"psi": sf, "protos": sf_projector(sf, projection)})
    spec = resolve_task(cfg.task, cfg.room_size, cfg.boxes, cfg.max_episode_steps)
    return offline.collect_replay(spec, cfg.replay_episodes, cfg.seed, views)


def test_random_policy_success_counts_the_replays_successful_episodes(tiny_set, tmp_path):
    cfg = config(replay_episodes=60, max_episode_steps=100)
    replay = replay_views(tiny_set, cfg)
    # put-near pays 10.0 only for the drop that succeeds (and ends the episode)
    assert replay.successes == int((replay.reward == 10.0).sum()) > 0
    diagnosis, _ = dg.diagnose(cfg, tiny_set.path, out=tmp_path / "d", quiet=True)
    expected = replay.successes / 60
    assert diagnosis.metrics["random_policy_success"] == pytest.approx(expected, abs=1e-6)


def write_set(like, prototypes: torch.Tensor, out):
    """A set artifact with these prototypes, made from the same sf, vae and dataset."""
    inputs = {k: like.input_artifact(k) for k in ("dataset", "sf", "vae")}
    writer = ArtifactWriter("set", {"hand_built": out.name, "k": len(prototypes)},
                            inputs=inputs, out=out)
    partial = writer.begin()
    save_file({"prototypes": prototypes.contiguous(),
               "counts": torch.ones(len(prototypes), dtype=torch.int64)},
              str(partial / SET_FILE))
    return writer.commit()


def test_prototypes_that_are_the_pairs_own_psi_act_as_one_group_per_pair(tiny_set, tmp_path):
    cfg = config()
    replay = replay_views(tiny_set, cfg)
    psi = replay.views.values["psi"][torch.from_numpy(replay.state_view)]  # (S, 6, d)
    own = write_set(tiny_set, psi.reshape(-1, psi.shape[-1]), tmp_path / "own")
    art, _ = dg.diagnose(cfg, own.path, out=tmp_path / "d", quiet=True)
    m = art.metrics
    assert m["distance_median_task"] == pytest.approx(0.0, abs=1e-3)
    assert m["prototypes_hit"] == m["pairs"]  # every pair has a prototype of its own
    assert m["value_r2_prototype"] == pytest.approx(m["value_r2_pair"], abs=1e-12)
    assert m["offline_success_embodied"] == m["offline_success_identity"]


def test_one_prototype_explains_no_value(tiny_set, tmp_path):
    one = write_set(tiny_set, torch.zeros(1, 8), tmp_path / "one")
    art, _ = dg.diagnose(config(), one.path, out=tmp_path / "d", quiet=True)
    assert art.metrics["prototypes_hit"] == 1
    assert art.metrics["value_r2_prototype"] == 0.0
    assert art.metrics["value_r2_pair"] > 0.0


# -- the tabular pieces by hand --------------------------------------------------------------
def chain_replay() -> offline.FixedReplay:
    """States 0 -> 1 -> 2: from 0, action 2 reaches 1 (r 0); from 1, action 3 ends (r 1);
    every other action stays put with r 0."""
    s = np.array([0, 0, 1, 1])
    a = np.array([2, 0, 3, 0])
    r = np.array([0.0, 0.0, 1.0, 0.0])
    s2 = np.array([1, 0, 2, 1])
    term = np.array([0.0, 0.0, 1.0, 0.0])
    return offline.FixedReplay(s, a, r, s2, term, state_view=np.arange(3), state_index={},
                     views=ViewTable(), episodes=1, successes=1)


def test_tabular_q_learning_and_algorithm2_with_one_group_per_pair_by_hand():
    tab = offline.Tabular(chain_replay(), gamma=0.5, max_iterations=100, tol=1e-12)
    q = tab.q_learning()
    assert q.converged
    expected = torch.zeros(3, 6, dtype=torch.float64)
    expected[1, 3], expected[0, 2] = 1.0, 0.5  # r, then gamma * max Q(1)
    expected[1, 0], expected[0, 0] = 0.5, 0.25  # staying put: gamma * max Q(self)
    torch.testing.assert_close(q.q, expected)
    identity = tab.algorithm2(torch.arange(18).view(3, 6), 18)
    assert identity.converged
    torch.testing.assert_close(identity.q, expected)
    values = tab.transition_values(q.q)
    assert offline.explained_share(values, tab.pair) == pytest.approx(1.0)  # deterministic
    assert offline.explained_share(values, torch.zeros(4, dtype=torch.long)) == 0.0


def test_explained_share_by_hand():
    values = torch.tensor([1.0, 3.0, 10.0, 10.0], dtype=torch.float64)
    groups = torch.tensor([0, 0, 1, 1])
    # total SS about the mean 6: 25 + 9 + 16 + 16 = 66; within: 1 + 1 + 0 + 0 = 2
    assert offline.explained_share(values, groups) == pytest.approx(1 - 2 / 66)


# -- bad input -----------------------------------------------------------------------------
def assert_refused(result, text, out):
    assert result.exit_code == 2, result.output
    assert text in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not out.exists() and not (out.parent / f".{out.name}.partial").exists()


@pytest.mark.parametrize(("args", "text"), [
    (["--task", "nope"], "known tasks: goal, pickup-grey-box, put-near"),
    (["--task", "put-near", "--episodes", "0"], "--episodes 0"),
    (["--task", "put-near", "--replay-episodes", "0"], "--replay-episodes 0"),
    (["--task", "goal", "--boxes", "2"], "--boxes applies to put-near only"),
])
def test_bad_options_are_one_line_and_write_nothing(tiny_set, tmp_path, args, text):
    out = tmp_path / "d"
    assert_refused(invoke("--set", tiny_set.path, *args, "--out", out), text, out)


@pytest.mark.parametrize("lost", ["sf", "vae"])
def test_a_set_whose_sf_or_vae_cannot_be_found_is_refused(tiny_set, tmp_path, lost):
    moved = tmp_path / "set"
    shutil.copytree(tiny_set.path, moved)
    manifest = json.loads((moved / "manifest.json").read_text())
    manifest["inputs"][lost]["path"] = str(tmp_path / "gone")
    manifest["inputs"][lost]["relpath"] = "../gone-too"
    (moved / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "d"
    assert_refused(invoke("--set", moved, "--task", "put-near", "--out", out),
                   f"its {lost} input", out)


def test_a_set_whose_dataset_is_gone_still_diagnoses_without_the_pretrain_distance(
        tiny_set, tmp_path):
    moved = tmp_path / "set"
    shutil.copytree(tiny_set.path, moved)
    sf_moved = tmp_path / "sf"
    shutil.copytree(tiny_set.input_artifact("sf").path, sf_moved)
    sf_manifest = json.loads((sf_moved / "manifest.json").read_text())
    sf_manifest["inputs"]["dataset"]["path"] = str(tmp_path / "gone")
    sf_manifest["inputs"]["dataset"]["relpath"] = "../gone-too"
    (sf_moved / "manifest.json").write_text(json.dumps(sf_manifest))
    manifest = json.loads((moved / "manifest.json").read_text())
    manifest["inputs"]["sf"]["path"] = str(sf_moved)
    (moved / "manifest.json").write_text(json.dumps(manifest))
    art, _ = dg.diagnose(config(), open_artifact(moved).path, out=tmp_path / "d", quiet=True)
    assert art.metrics["distance_median_pretrain"] is None
    assert "n/a (dataset not found)" in (art.path / dg.REPORT_FILE).read_text()


def test_shaped_sweeps_by_hand():
    """One sweep with the oracle potential Phi = V* already points state 0 the right way;
    unshaped, one sweep leaves state 0 all zeros (the reward is two steps away)."""
    tab = offline.Tabular(chain_replay(), gamma=0.5, max_iterations=100, tol=1e-12)
    plain = tab.shaped_sweeps(1, None)
    assert plain[0].abs().max() == 0.0 and plain[1, 3] == 1.0
    phi = torch.tensor([0.5, 1.0, 0.0], dtype=torch.float64)  # V*(0), V*(1), terminal
    shaped = tab.shaped_sweeps(1, phi)
    # Q_s(0, 2) = 0 + 0.5 * 1.0 - 0.5 = 0; Q_s(0, 0) = 0.5 * 0.5 - 0.5 = -0.25: 2 is best
    assert shaped[0, 2] == pytest.approx(0.0) and shaped[0, 0] == pytest.approx(-0.25)
    # at convergence shaping changes no greedy action: Q_s = Q* - Phi
    converged = tab.shaped_sweeps(200, phi)
    q = tab.q_learning().q
    torch.testing.assert_close(converged, q - phi[:, None] * (tab.pair_counts.view(3, 6) > 0))


def test_returns_to_go_restart_at_each_episodes_end():
    reward = np.array([1.0, 0.0, 2.0, 4.0, 1.0])
    ended = np.array([0.0, 0.0, 1.0, 0.0, 1.0])  # episodes [0, 2] and [3, 4]
    got = offline.returns_to_go(reward, ended, 0.5)
    assert got.tolist() == [1.0 + 0.25 * 2.0, 1.0, 2.0, 4.5, 1.0]


def test_diagnosis_reports_offline_shaping(tiny_set, tmp_path):
    art, _ = dg.diagnose(config(), tiny_set.path, out=tmp_path / "d", quiet=True)
    for k in offline.SHAPING_SWEEPS:
        for name in dg.SHAPING_POLICIES:
            assert 0.0 <= art.metrics[f"offline_success_{name}_k{k}"] <= 1.0
    assert "shaped by the set's V_proj (ours)" in dg.read_report(art)
    assert "shaped by the set's mean returns (ours" in dg.read_report(art)


def test_split_groups_by_hand():
    """Each group splits at the lower median of its seen pairs' values: pairs above it move
    to group g + n_groups; unseen pairs and groups of equal values stay."""
    tab = offline.Tabular(chain_replay(), gamma=0.5, max_iterations=100, tol=1e-12)
    seen = tab.pair_counts > 0  # (18,): the chain's states 0 and 1 are seen, 2 is terminal
    groups = torch.zeros(3, 6, dtype=torch.int64)
    groups[1] = 1  # group 0: state 0's pairs (and state 2's, unseen); group 1: state 1's
    values = torch.arange(18, dtype=torch.float64)
    values[6:12] = 7.0  # state 1: all equal, no split
    split = offline.split_groups(groups, 2, tab, values)
    flat, base = split.reshape(-1), groups.reshape(-1)
    assert torch.equal(flat[~seen], base[~seen])  # unseen pairs stay
    assert (flat[6:12][seen[6:12]] == 1).all()  # equal values: not split
    # state 0's seen pairs are (0, 0) and (0, 2), values 0 and 2: the lower median is 0, so
    # (0, 2) moves to group 0 + 2
    assert seen[:6].tolist() == [True, False, True, False, False, False]
    assert flat[0] == 0 and flat[2] == 2
    assert int(split.max()) == 2


def test_diagnosis_screens_splitting_prototypes_offline(tiny_set, tmp_path):
    art, _ = dg.diagnose(config(), tiny_set.path, out=tmp_path / "d", quiet=True)
    m = art.metrics
    for name in ("split", "split_random", "split_oracle"):
        assert 0.0 <= m[f"offline_success_{name}"] <= 1.0
        # a finer partition never explains less of the value's variance, and hits at least
        # as many groups, at most twice as many
        assert m[f"value_r2_{name}"] >= m["value_r2_prototype"] - 1e-9
        assert m["prototypes_hit"] <= m[f"groups_hit_{name}"] <= 2 * m["prototypes_hit"]
    assert "split at its V_proj targets' median (ours)" in dg.read_report(art)


# -- forward-backward's zero-shot policy (--fb) ----------------------------------------------
def test_fb_zero_shot_is_scored_beside_the_random_policy(tiny_set, tiny_fb, tmp_path):
    out = tmp_path / "d"
    args = ["--set", tiny_set.path, "--task", "put-near", "--episodes", 20,
            "--replay-episodes", 60, "--max-episode-steps", 100]
    result = invoke(*args, "--fb", tiny_fb[0].path, "--out", out, "--json")
    assert result.exit_code == 0, result.output
    m = json.loads(result.output)["metrics"]
    assert 0 <= m["fb_zero_shot"] <= 1 and 0 < m["fb_zero_shot_rewarded_episodes"] <= 20
    assert open_artifact(out).inputs["fb"]["id"] == tiny_fb[0].id
    assert "fb_zero_shot" in (out / dg.REPORT_FILE).read_text()
    plain = invoke(*args, "--out", tmp_path / "plain", "--json")  # without --fb: as before
    assert "fb_zero_shot" not in json.loads(plain.output)["metrics"]
    assert "fb" not in open_artifact(tmp_path / "plain").inputs
    refused = invoke(*args, "--fb", tiny_set.path, "--out", tmp_path / "bad")
    assert_refused(refused, "is a set artifact, but an fb artifact is needed", tmp_path / "bad")


def test_fb_task_vector_sums_the_first_rewarded_episodes(tiny_set, tiny_fb):
    """z from the rewarded transitions of the first 20 rewarded episodes alone: a reward
    in a later episode does not move it."""
    from esc_cli.analysis.fbzeroshot import episode_of, infer_task
    from esc_cli.pretrain.fb import load_fb
    from esc_cli.pretrain.fbnets import task_vector
    from esc_cli.pretrain.networks import one_hot_view

    fb = load_fb(tiny_fb[0].path)
    replay = replay_views(tiny_set, config(replay_episodes=60, max_episode_steps=100))
    z, used = infer_task(fb, replay, episodes=2)
    episode, rewarded = episode_of(replay), np.flatnonzero(replay.reward != 0)
    first = np.unique(episode[rewarded])[:2]
    rows = rewarded[np.isin(episode[rewarded], first)]
    views = replay.views.views[torch.from_numpy(replay.state_view[replay.next_state[rows]])]
    b = fb.backward_map(one_hot_view(views)).detach()
    expected = task_vector((torch.from_numpy(replay.reward[rows]).float()[:, None] * b).sum(0))
    assert used == 2 and torch.allclose(z, expected)
    assert episode[0] == 0 and episode[-1] == 59  # 60 episodes, numbered from where each ends
