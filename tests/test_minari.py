"""esc export/import minari with the real minari package: what minari.load_dataset reads back,
the byte-identical round trip, MiniGrid datasets made with Minari itself, and refusals.

Every Minari root is a tmp directory (``--minari-path``, and MINARI_DATASETS_PATH for
Minari's own calls), so nothing touches ~/.minari.
"""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import minari
import minigrid  # noqa: F401  (registers the MiniGrid ids)
import numpy as np
import pytest
import zarr
from minari.data_collector import EpisodeBuffer
from typer.testing import CliRunner

from esc_cli.base.artifacts import open_artifact
from esc_cli.base.writer import ArtifactWriter
from esc_cli.cli import app
from esc_cli.interop.minari_io import using_root
from esc_cli.pretrain.collect import ARRAYS, CollectConfig, collect, create_store
from esc_cli.pretrain.vae import VAEConfig, train_vae

runner = CliRunner()
ID = "esc/tiny-random-v0"


def arrays(path) -> dict:
    group = zarr.open_group(str(path / "data.zarr"), mode="r")
    return {name: group[name][:] for name in ARRAYS}


def esc_episodes(data: dict) -> list[np.ndarray]:
    """Row indices of each (domain, episode), in row order."""
    key = data["domain"].astype(np.int64) * 1_000_000 + data["episode"]
    cuts = np.flatnonzero(np.diff(key)) + 1
    return np.split(np.arange(len(key)), cuts)


def one_line(result) -> str:
    """The error line of a refused command: exit 2, one line (after the progress bar, if the
    refusal came while writing)."""
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert "Traceback" not in result.output
    assert all(line.startswith(("export minari", "import minari")) for line in lines[:-1]), (
        result.output)
    assert lines[-1].startswith("error: "), result.output
    return lines[-1]


def export(dataset_path, root, dataset_id=ID, *extra):
    return runner.invoke(app, ["export", "minari", str(dataset_path), "--dataset-id", dataset_id,
                               "--minari-path", str(root), *extra])


def load(root, dataset_id=ID):
    with using_root(root):
        return minari.load_dataset(dataset_id)


@pytest.fixture(autouse=True)
def no_home(tmp_path, monkeypatch):
    """Minari's default root points into the test's tmp dir, never at ~/.minari."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "default-minari-root"))


@pytest.fixture(scope="module")
def exported(tiny_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    result = export(tiny_dataset.path, root)
    assert result.exit_code == 0, result.output
    return root


@pytest.fixture(scope="module")
def imported(exported, tmp_path_factory):
    out = tmp_path_factory.mktemp("imported") / "dataset"
    result = runner.invoke(app, ["import", "minari", ID, "--minari-path", str(exported),
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    return open_artifact(out, kind="dataset")


# -- export: what Minari reads back ----------------------------------------------------------
def test_load_dataset_iterates_the_same_numbers(tiny_dataset, exported):
    data = arrays(tiny_dataset.path)
    dataset = load(exported)
    assert dataset.observation_space == gym.spaces.Box(0, 255, (7, 7, 3), np.uint8)
    assert dataset.action_space == gym.spaces.Discrete(6)
    episodes = esc_episodes(data)
    assert dataset.total_episodes == len(episodes) == 3 * 700 // 50
    assert dataset.total_steps == len(data["action"])
    metas = list(dataset.storage.get_episode_metadata(range(len(episodes))))
    for rows, episode, meta in zip(episodes, dataset.iterate_episodes(), metas, strict=True):
        assert len(episode) == len(rows)
        views = np.concatenate([data["obs"][rows], data["next_obs"][rows[-1:]]])  # T + 1
        assert episode.observations.dtype == np.uint8
        assert np.array_equal(episode.observations, views)
        assert np.array_equal(episode.actions, data["action"][rows])
        assert not episode.rewards.any()
        assert np.array_equal(episode.terminations, data["terminated"][rows])
        assert np.array_equal(episode.truncations, data["truncated"][rows])
        assert meta["domain"] == data["domain"][rows[0]]
        assert meta["esc_episode"] == data["episode"][rows[0]]
    metadata = dataset.storage.metadata
    assert metadata["esc_dataset_id"] == tiny_dataset.id
    assert metadata["esc_config"] == tiny_dataset.config
    assert len(metadata["esc_domains"]) == 3
    assert metadata["jpeg_encoding"] is False  # raw views, not lossy JPEG
    with using_root(exported):
        assert ID in minari.list_local_datasets()  # Minari's own listing finds it
    assert not [p for p in exported.iterdir() if p.name.startswith(".")]  # no staging left


def test_round_trip_is_byte_identical(tiny_dataset, imported):
    before, after = arrays(tiny_dataset.path), arrays(imported.path)
    for name in ("obs", "next_obs", "action"):
        assert before[name].dtype == after[name].dtype
        assert before[name].tobytes() == after[name].tobytes(), name
    # an esc export comes back with its own domains and layout, so every array is the same
    assert all(np.array_equal(before[k], after[k]) for k in ARRAYS)
    config = imported.config
    assert config["source"] == "minari" and config["minari_id"] == ID
    assert config["minari_dataset_version"] == 0 and config["minari_version"] == minari.__version__
    assert config["domain_labels"] == "esc" and config["esc_dataset_id"] == tiny_dataset.id
    assert (config["domains"], config["samples_per_domain"]) == (3, 700)
    assert imported.manifest["domains"] == tiny_dataset.manifest["domains"]
    assert imported.id != tiny_dataset.id  # an import is its own artifact


def test_imported_dataset_trains(imported, tmp_path):
    vae, _ = train_vae(VAEConfig(latent_dim=4, hidden=16, steps=3, batch_size=32,
                                 eval_per_domain=10), imported.path, out=tmp_path / "vae",
                       quiet=True, threads=1)
    assert vae.inputs["dataset"]["id"] == imported.id


def test_cut_last_episode_keeps_its_flags(tmp_path):
    """130 samples of 50-step episodes: the last episode of each domain is cut at 30 steps,
    neither terminated nor truncated; Minari keeps it so and the round trip is exact."""
    ds, _ = collect(CollectConfig(domains=2, samples_per_domain=130, episode_length=50),
                    out=tmp_path / "ds", quiet=True)
    root = tmp_path / "minari"
    assert export(ds.path, root, "cut-v3").exit_code == 0
    lengths = [len(e) for e in load(root, "cut-v3")]
    assert lengths == [50, 50, 30, 50, 50, 30]
    last = list(load(root, "cut-v3"))[2]
    assert not last.truncations.any() and not last.terminations.any()
    result = runner.invoke(app, ["import", "minari", "cut-v3", "--minari-path", str(root),
                                 "--out", str(tmp_path / "back"), "--json"])
    assert result.exit_code == 0, result.output
    back = open_artifact(tmp_path / "back")
    assert back.config["minari_dataset_version"] == 3
    before, after = arrays(ds.path), arrays(back.path)
    assert all(np.array_equal(before[k], after[k]) for k in ARRAYS)


def test_force_replaces_an_existing_export(tiny_dataset, tmp_path):
    root = tmp_path / "minari"
    assert export(tiny_dataset.path, root).exit_code == 0
    main = root / ID / "data" / "main_data.hdf5"
    stamp = main.stat().st_mtime_ns
    line = one_line(export(tiny_dataset.path, root))
    assert "already exists" in line and "--force" in line
    assert main.stat().st_mtime_ns == stamp  # untouched
    assert export(tiny_dataset.path, root, ID, "--force").exit_code == 0
    assert main.stat().st_mtime_ns != stamp
    assert load(root).total_steps == 3 * 700
    assert sorted(p.name for p in (root / "esc").iterdir()) == ["namespace_metadata.json",
                                                                 "tiny-random-v0"]


def test_malformed_id_is_one_line(tiny_dataset, tmp_path):
    line = one_line(export(tiny_dataset.path, tmp_path / "m", "no-version"))
    assert "-vN" in line
    assert not (tmp_path / "m").exists()


def test_export_refuses_rows_that_are_not_one_sequence(tmp_path):
    """A dataset artifact whose x' is not the next x within an episode cannot be Minari
    episodes of T + 1 views: refused, and no Minari dataset or staging directory is left."""
    n = 20
    writer = ArtifactWriter("dataset", {"domains": 1, "samples_per_domain": n, "hand": 1},
                            out=tmp_path / "ds")
    partial = writer.begin()
    group = create_store(partial / "data.zarr", n, {})
    rng = np.random.default_rng(0)
    group["obs"][:] = rng.integers(0, 3, (n, 7, 7, 3), dtype=np.uint8)
    group["next_obs"][:] = rng.integers(0, 3, (n, 7, 7, 3), dtype=np.uint8)
    group["step"][:] = np.arange(n)
    writer.shapes = {"obs": [n, 7, 7, 3]}
    ds = writer.commit()
    root = tmp_path / "minari"
    line = one_line(export(ds.path, root, "broken-v0"))
    assert "not one sequence" in line
    assert list(root.iterdir()) == []


# -- import of datasets made with Minari itself ----------------------------------------------
def random_minigrid_episodes(env_id: str, episodes: int, seed: int, actions=range(6),
                             max_steps: int = 20) -> list[dict]:
    """Uniform-random episodes of a real MiniGrid env: dict observations, as MiniGrid gives."""
    env = gym.make(env_id, max_steps=max_steps)
    rng = np.random.default_rng(seed)
    out = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        seen, taken, term, trunc = [obs], [], [], []
        while True:
            action = int(rng.choice(list(actions)))
            obs, _, terminated, truncated, _ = env.step(action)
            seen.append(obs)
            taken.append(action)
            term.append(terminated)
            trunc.append(truncated)
            if terminated or truncated:
                break
        out.append({"direction": np.array([o["direction"] for o in seen]),
                    "image": np.stack([o["image"] for o in seen]),
                    "mission": [o["mission"] for o in seen],
                    "actions": np.array(taken), "terminations": np.array(term),
                    "truncations": np.array(trunc)})
    return out


MINIGRID_OBS = gym.spaces.Dict({
    "direction": gym.spaces.Discrete(4),
    "image": gym.spaces.Box(0, 255, (7, 7, 3), np.uint8),
    "mission": gym.spaces.Text(max_length=64, charset="abcdefghijklmnopqrstuvwxyz "),
})


def make_minari(root, dataset_id, episodes, observation_space=MINIGRID_OBS,
                action_space=gym.spaces.Discrete(7), observations=None):
    """A real Minari dataset written by Minari's own create_dataset_from_buffers."""
    buffers = []
    for i, e in enumerate(episodes):
        obs = observations[i] if observations is not None else {
            "direction": e["direction"], "image": e["image"], "mission": e["mission"]}
        buffers.append(EpisodeBuffer(observations=obs, actions=e["actions"],
                                     rewards=np.zeros(len(e["actions"])),
                                     terminations=e["terminations"],
                                     truncations=e["truncations"]))
    with using_root(root):
        minari.create_dataset_from_buffers(dataset_id, buffers, observation_space=observation_space,
                                           action_space=action_space, algorithm_name="random")


def import_(root, dataset_id, out, *extra):
    return runner.invoke(app, ["import", "minari", dataset_id, "--minari-path", str(root),
                               "--out", str(out), *extra])


def test_import_of_a_minigrid_dataset_as_one_domain(tmp_path):
    episodes = random_minigrid_episodes("MiniGrid-Empty-5x5-v0", 3, seed=0)
    cut = episodes[1]  # a shorter episode: 7 steps, cut (neither flag at its end)
    for key in ("direction", "image", "mission"):
        cut[key] = cut[key][:8]
    for key in ("actions", "terminations", "truncations"):
        cut[key] = cut[key][:7]
    root = tmp_path / "minari"
    make_minari(root, "minigrid/empty-random-v1", episodes)
    result = import_(root, "minigrid/empty-random-v1", tmp_path / "ds")
    assert result.exit_code == 0, result.output
    ds = open_artifact(tmp_path / "ds", kind="dataset")
    data = arrays(ds.path)
    assert ds.config["domain_labels"] == "one" and ds.config["domains"] == 1
    assert ds.config["samples_per_domain"] == len(data["action"]) == 20 + 7 + 20
    assert ds.config["minari_dataset_version"] == 1
    start = 0
    for i, e in enumerate(episodes):
        rows = slice(start, start + len(e["actions"]))
        assert np.array_equal(data["obs"][rows], e["image"][:-1])
        assert np.array_equal(data["next_obs"][rows], e["image"][1:])
        assert np.array_equal(data["action"][rows], e["actions"])
        assert (data["episode"][rows] == i).all() and (data["domain"][rows] == 0).all()
        assert np.array_equal(data["step"][rows], np.arange(len(e["actions"])))
        assert np.array_equal(data["truncated"][rows], e["truncations"])
        start = rows.stop
    # one domain per episode needs equal lengths: refused here, one line, nothing written
    line = one_line(import_(root, "minigrid/empty-random-v1", tmp_path / "ep",
                            "--domain-labels", "episode"))
    assert "7 to 20 steps" in line and "--domain-labels one" in line
    assert not (tmp_path / "ep").exists() and not list(tmp_path.glob(".ep*"))
    line = one_line(import_(root, "minigrid/empty-random-v1", tmp_path / "esc",
                            "--domain-labels", "esc"))
    assert "not an esc export" in line


def test_import_one_domain_per_episode(tmp_path):
    episodes = random_minigrid_episodes("MiniGrid-Empty-6x6-v0", 3, seed=5, actions=(0, 1))
    root = tmp_path / "minari"
    make_minari(root, "turns-v0", episodes)  # only turning: never ends early, 20 steps each
    result = import_(root, "turns-v0", tmp_path / "ds", "--domain-labels", "episode")
    assert result.exit_code == 0, result.output
    ds = open_artifact(tmp_path / "ds")
    data = arrays(ds.path)
    assert (ds.config["domains"], ds.config["samples_per_domain"]) == (3, 20)
    assert np.array_equal(data["domain"], np.repeat(np.arange(3), 20))


def test_done_action_is_refused_or_its_episodes_dropped(tmp_path):
    episodes = random_minigrid_episodes("MiniGrid-Empty-5x5-v0", 3, seed=1)
    episodes[2]["actions"][[3, 9]] = 6  # MiniGrid's done (a no-op step in Empty)
    root = tmp_path / "minari"
    make_minari(root, "with-done-v0", episodes)
    line = one_line(import_(root, "with-done-v0", tmp_path / "ds"))
    assert "2 steps in 1 of 3 episodes" in line and "done" in line and "--drop-done" in line
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob(".ds*"))
    result = import_(root, "with-done-v0", tmp_path / "ds", "--drop-done")
    assert result.exit_code == 0, result.output
    ds = open_artifact(tmp_path / "ds")
    assert ds.config["episodes"] == 2 and ds.config["dropped_done_episodes"] == 1
    data = arrays(ds.path)
    assert data["action"].max() <= 5
    assert np.array_equal(data["obs"], np.concatenate([e["image"][:-1] for e in episodes[:2]]))


def test_refuses_observations_that_are_not_minigrid_views(tmp_path):
    root = tmp_path / "minari"
    vectors = [np.zeros((5, 4), np.float32), np.ones((4, 4), np.float32)]
    episodes = [{"actions": np.zeros(len(v) - 1, np.int64),
                 "terminations": np.zeros(len(v) - 1, bool),
                 "truncations": np.arange(len(v) - 1) == len(v) - 2} for v in vectors]
    make_minari(root, "vectors-v0", episodes, gym.spaces.Box(-1, 1, (4,), np.float32),
                gym.spaces.Discrete(2), observations=vectors)
    line = one_line(import_(root, "vectors-v0", tmp_path / "ds"))
    assert "not MiniGrid's 7x7x3 views" in line and "Box(" in line
    # right shape, but cell values MiniGrid never produces (an RGB patch, say)
    minigrid_like = random_minigrid_episodes("MiniGrid-Empty-5x5-v0", 1, seed=2)
    patch = minigrid_like[0]["image"].copy()
    patch[3, 2, 2, 1] = 200
    make_minari(root, "patches-v0", minigrid_like,
                gym.spaces.Box(0, 255, (7, 7, 3), np.uint8), observations=[patch])
    line = one_line(import_(root, "patches-v0", tmp_path / "ds"))
    assert "color value 200" in line and "not MiniGrid views" in line
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob(".ds*"))


def test_missing_id_is_one_line_and_downloads_nothing(exported, tmp_path):
    line = one_line(import_(exported, "esc/absent-v0", tmp_path / "ds"))
    assert "no such Minari dataset" in line and "downloads nothing" in line
    assert ID in line  # what is there instead
    assert not (tmp_path / "ds").exists()
    nowhere = tmp_path / "no-root"
    line = one_line(import_(nowhere, "esc/absent-v0", tmp_path / "ds"))
    assert "no such Minari dataset" in line
    assert not nowhere.exists()  # not even Minari's root was created


BLOCKED = """
import sys
sys.modules["minari"] = None  # as if the [minari] extra were not installed
from esc_cli.cli import app
app(sys.argv[1:])
"""


@pytest.mark.parametrize("args", [["export", "minari", "DATASET", "--dataset-id", "a/b-v0"],
                                  ["import", "minari", "a/b-v0", "--out", "OUT"]])
def test_without_the_extra_installed_is_one_line(tiny_dataset, tmp_path, args):
    args = [str(tiny_dataset.path) if a == "DATASET" else str(tmp_path / "out") if a == "OUT"
            else a for a in args]
    result = subprocess.run([sys.executable, "-c", BLOCKED, *args, "--minari-path",
                             str(tmp_path / "root")], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install -e '.[minari]'" in lines[0]
    assert list(tmp_path.iterdir()) == []
