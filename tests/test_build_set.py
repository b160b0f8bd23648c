"""esc build-set: distinct pairs, weighted k-means, the stage end to end, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from esc_cli.base.artifacts import open_artifact
from esc_cli.cli import app
from esc_cli.pretrain.embodied_set import (
    BuildSetConfig,
    build_set,
    distinct,
    fit_ranges,
    kmeans,
    load_set,
)
from esc_cli.pretrain.projection import Projection

runner = CliRunner()


# -- the k-means core on data with known clusters ----------------------------------------------
def blobs(seed: int = 0, k: int = 12, per: int = 60, d: int = 6):
    """k well separated Gaussian blobs; every point repeated 1..5 times (weights)."""
    gen = torch.Generator().manual_seed(seed)
    centres = torch.randn(k, d, generator=gen) * 20  # (k, d)
    points = centres.repeat_interleave(per, 0) + 0.3 * torch.randn(k * per, d, generator=gen)
    weights = torch.randint(1, 6, (k * per,), generator=gen)
    return centres, points, weights


def test_kmeans_prototypes_land_on_known_clusters():
    centres, points, weights = blobs()
    result = kmeans(points, weights, k=12, seed=0)
    assert result.init == "k-means++"  # auto: k-means++ is cheap here
    # every true centre has exactly one prototype next to it (the count-weighted mean)
    d = torch.cdist(centres, result.centres)  # (12, 12)
    nearest = d.argmin(1)
    assert sorted(nearest.tolist()) == list(range(12))
    assert d.min(1).values.max() < 0.2
    labels = result.labels.view(12, 60)
    assert all(len(set(row.tolist())) == 1 for row in labels)  # one cluster per blob
    # the objective is the weighted sum of squared distances to the centres returned
    sq = ((points - result.centres[result.labels]) ** 2).sum(1).double()
    assert result.objective == pytest.approx(float((sq * weights).sum()), rel=1e-4)
    assert all(a >= b - 1e-6 * a for a, b in zip(result.history, result.history[1:],
                                                strict=False))  # Lloyd never gets worse


@pytest.mark.parametrize("init", ["k-means++", "random"])
def test_weights_give_the_objective_of_repeated_points(init):
    _, points, weights = blobs(seed=1, k=5, per=30, d=3)
    result = kmeans(points, weights, k=8, seed=3, init=init, tol=0.0, max_iter=100)
    assert result.init == init
    repeated = points.repeat_interleave(weights, 0)  # every sample, repeats included
    _, sq = Projection(result.centres).nearest_index(repeated)
    assert float(sq.double().sum()) == pytest.approx(result.objective, rel=1e-4)
    # the weighted centres are the means of the repeated samples of their clusters
    labels, _ = Projection(result.centres).nearest_index(repeated)
    for j in labels.unique()[:3]:
        assert torch.allclose(repeated[labels == j].mean(0), result.centres[j], atol=1e-4)


@pytest.mark.parametrize("init", ["k-means++", "random"])
def test_kmeans_is_deterministic_and_seeded(init):
    _, points, weights = blobs(seed=2)
    a = kmeans(points, weights, k=20, seed=5, init=init)
    b = kmeans(points, weights, k=20, seed=5, init=init)
    c = kmeans(points, weights, k=20, seed=6, init=init)
    assert torch.equal(a.centres, b.centres) and torch.equal(a.labels, b.labels)
    assert not torch.equal(a.centres, c.centres)


def test_kmeans_reseeds_empty_clusters_and_stops_at_max_iter():
    # three pairs with one psi and most of the mass: the start takes all three, two of the
    # clusters are empty after the first assignment and move to the costliest points
    points = torch.tensor([[0.0], [0.0], [0.0], [10.0], [20.0]])
    weights = torch.tensor([10_000, 10_000, 10_000, 1, 1])
    result = kmeans(points, weights, k=3, seed=0, max_iter=20, tol=0.0, init="random")
    assert result.history[0] == 500.0  # 10^2 + 20^2: the start sat on the heavy point
    assert sorted(float(c) for c in result.centres.squeeze(1)) == [0.0, 10.0, 20.0]
    assert result.objective == 0.0
    assert kmeans(points, weights, k=3, seed=0, max_iter=1, tol=0.0).iterations == 1


def test_distinct_pairs_count_every_sample():
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 2, size=(500, 7, 7, 3), dtype=np.uint8)
    obs[:, 1:] = 0  # 8 distinct views x 6 actions: many repeats
    obs[:, 0, 1:] = 0
    action = rng.integers(0, 6, size=500).astype(np.uint8)
    keys, obs_u, action_u, counts = distinct({"obs": obs, "action": action})
    assert counts.sum() == 500 and len(keys) == len(np.unique(keys)) < 500
    rows = {(o.tobytes(), int(a)) for o, a in zip(obs, action, strict=True)}
    assert len(rows) == len(keys)
    for o, a, c in zip(obs_u[:20], action_u[:20], counts[:20], strict=True):
        same = (obs == o).all(axis=(1, 2, 3)) & (action == a)
        assert same.sum() == c


def test_fit_ranges_spread_over_domains():
    assert fit_ranges(3, 100, 300) == [(0, 300)]
    assert fit_ranges(3, 100, 1000) == [(0, 300)]
    assert fit_ranges(3, 100, 31) == [(0, 11), (100, 110), (200, 210)]
    assert sum(b - a for a, b in fit_ranges(150, 2000, 10_001)) == 10_001


# -- the stage end to end --------------------------------------------------------------------------
@pytest.fixture(scope="session")
def tiny_sf(tiny_dataset, tmp_path_factory):
    """A tiny but real vae and sf trained on the tiny dataset (a few steps each)."""
    from esc_cli.pretrain.sf import SFConfig, train_sf
    from esc_cli.pretrain.vae import VAEConfig, train_vae

    root = tmp_path_factory.mktemp("set_inputs")
    vae, _ = train_vae(VAEConfig(latent_dim=8, hidden=32, steps=20, batch_size=64,
                                 eval_per_domain=50), tiny_dataset.path, out=root / "vae",
                       quiet=True)
    sf, _ = train_sf(SFConfig(steps=20, batch_size=64, hidden=32, head_hidden=16,
                              eval_per_domain=50), tiny_dataset.path, vae.path,
                     out=root / "sf", quiet=True)
    return sf


@pytest.fixture(scope="session")
def tiny_set(tiny_dataset, tiny_sf, tmp_path_factory):
    out = tmp_path_factory.mktemp("set") / "set"
    artifact, skipped = build_set(BuildSetConfig(k=32, seed=0), tiny_dataset.path,
                                  tiny_sf.path, out=out, quiet=True)
    assert not skipped
    return artifact


def test_set_artifact_layout_and_metrics(tiny_set, tiny_dataset, tiny_sf):
    prototypes, counts = load_set(tiny_set.path)
    assert prototypes.shape == (32, 8) and prototypes.dtype == torch.float32
    assert counts.shape == (32,) and counts.dtype == torch.int64
    n = tiny_dataset.config["domains"] * tiny_dataset.config["samples_per_domain"]
    metrics = tiny_set.metrics
    assert int(counts.sum()) == n == metrics["samples_assigned"]
    assert metrics["empty_clusters"] == int((counts == 0).sum())
    assert metrics["cluster_size_max"] == int(counts.max())
    assert metrics["cluster_size_min"] <= metrics["cluster_size_median"] <= (
        metrics["cluster_size_max"])
    assert tiny_set.inputs["sf"]["id"] == tiny_sf.id
    assert tiny_set.inputs["dataset"]["id"] == tiny_dataset.id
    assert tiny_set.inputs["vae"]["id"] == tiny_sf.inputs["vae"]["id"]
    assert tiny_set.config["fit_samples"] == n and tiny_set.config["latent_dim"] == 8


def test_counts_and_inertia_match_a_direct_assignment(tiny_set, tiny_dataset, tiny_sf):
    """Recompute psi of every sample directly and project it: same counts, same inertia."""
    from esc_cli.base.data import open_dataset
    from esc_cli.pretrain.sf import load_sf

    group = open_dataset(tiny_dataset)
    net = load_sf(tiny_sf)
    with torch.no_grad():
        psi = net.psi(torch.from_numpy(group["obs"][:]),
                      torch.from_numpy(group["action"][:]).long())  # (n, d)
    prototypes, counts = load_set(tiny_set.path)
    index, sq_dist = Projection(prototypes).nearest_index(psi)
    assert torch.equal(torch.bincount(index, minlength=32), counts)
    assert float(sq_dist.double().sum()) == pytest.approx(tiny_set.metrics["inertia"], rel=1e-3)


def test_fit_on_a_subset_still_assigns_every_sample(tiny_set, tiny_dataset, tiny_sf, tmp_path):
    artifact, _ = build_set(BuildSetConfig(k=16, fit_samples=300), tiny_dataset.path,
                            tiny_sf.path, out=tmp_path / "s", quiet=True)
    _, counts = load_set(artifact)
    assert int(counts.sum()) == 2100 == artifact.metrics["samples_assigned"]
    assert artifact.config["fit_samples"] == 300
    assert artifact.metrics["inertia"] >= artifact.metrics["fit_inertia"] * 0.99  # more samples


def test_same_inputs_give_same_id_and_identical_prototypes(tiny_set, tiny_dataset, tiny_sf,
                                                           tmp_path):
    again, skipped = build_set(BuildSetConfig(k=32, seed=0), tiny_dataset.path, tiny_sf.path,
                               out=tmp_path / "again", quiet=True)
    assert not skipped and again.id == tiny_set.id
    a, ca = load_set(tiny_set)
    b, cb = load_set(again)
    assert torch.equal(a, b) and torch.equal(ca, cb)
    _, skipped = build_set(BuildSetConfig(k=32, seed=0), tiny_dataset.path, tiny_sf.path,
                           out=tmp_path / "again", quiet=True)
    assert skipped
    other, _ = build_set(BuildSetConfig(k=32, seed=1), tiny_dataset.path, tiny_sf.path,
                         out=tmp_path / "other", quiet=True)
    assert other.id != tiny_set.id and not torch.equal(load_set(other)[0], a)


def test_cli_json(tiny_dataset, tiny_sf, tmp_path):
    out = tmp_path / "cli"
    result = runner.invoke(app, ["build-set", "--dataset", str(tiny_dataset.path), "--sf",
                                 str(tiny_sf.path), "--k", "8", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    manifest = json.loads(result.stdout)
    assert manifest["kind"] == "set" and manifest["config"]["k"] == 8
    assert open_artifact(out, kind="set").id == manifest["id"]


# -- bad input: one line, exit 2, nothing written ----------------------------------------------
def bad(args: list[str], tmp_path, match: str) -> None:
    out = tmp_path / "bad"
    result = runner.invoke(app, ["build-set", *args, "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert match in result.output
    assert "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    # one error line, the last; a check that needs the data (k > distinct pairs) comes after
    # the fit pass has drawn its progress bar
    assert lines[-1].startswith("error:") and len(lines) <= 2, result.output
    assert sum("error" in line for line in lines) == 1, result.output
    assert not out.exists() and not (tmp_path / ".bad.partial").exists()


def test_bad_k(tiny_dataset, tiny_sf, tmp_path):
    common = ["--dataset", str(tiny_dataset.path), "--sf", str(tiny_sf.path)]
    bad([*common, "--k", "0"], tmp_path, "--k 0: must be at least 1")
    bad([*common, "--k", "5000"], tmp_path, "larger than the 2100 samples")
    bad([*common, "--k", "200", "--fit-samples", "100"], tmp_path, "larger than the 100")
    bad([*common, "--fit-samples", "9999"], tmp_path, "holds only 2100")
    bad([*common, "--k", "2100"], tmp_path, "distinct (x, a)")


def test_wrong_artifact_kinds(tiny_dataset, tiny_sf, tmp_path):
    bad(["--dataset", str(tiny_sf.path), "--sf", str(tiny_sf.path)], tmp_path,
        "is an sf artifact")
    bad(["--dataset", str(tiny_dataset.path), "--sf", str(tiny_dataset.path)], tmp_path,
        "is a dataset artifact")
    bad(["--dataset", str(tmp_path / "nope"), "--sf", str(tiny_sf.path)], tmp_path,
        "no such directory")


def test_sf_of_another_dataset_is_refused(tiny_sf, tmp_path):
    from esc_cli.pretrain.collect import CollectConfig, collect

    other, _ = collect(CollectConfig(domains=1, samples_per_domain=100, episode_length=20,
                                     seed=1), out=tmp_path / "other_ds", quiet=True)
    bad(["--dataset", str(other.path), "--sf", str(tiny_sf.path)], tmp_path,
        "this sf was trained on dataset")
