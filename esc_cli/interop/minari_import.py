"""`esc import minari`: a local Minari dataset to an esc dataset artifact.

**Import.** A locally present Minari dataset whose observations are MiniGrid 7x7x3 views
(a Box, or the ``image`` of a Dict observation, as MiniGrid's own envs have) and whose
actions lie in 0..5 becomes a normal ``dataset`` artifact: obs = observations[:-1],
next_obs = observations[1:], the actions, episode/step, the stored flags. Domain labels
(``domain_labels``): ``esc`` restores an esc export's own domains and layout; ``one`` puts
every sample in domain 0; ``episode`` makes each episode its own domain (esc's readers need
the same number of rows in every domain, so all episodes must have one length); ``auto``
is ``esc`` where the episodes carry esc's metadata and line up, else ``one``. MiniGrid's
``done`` (action 6) is not one of esc's actions: a dataset that uses it is refused, or with
``drop_done`` the episodes that use it are left out (counted in the config).
Nothing is ever downloaded.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from esc_cli.base.artifacts import Artifact, EscError, dir_bytes
from esc_cli.base.console import progress
from esc_cli.base.data import OBS_SHAPE
from esc_cli.base.writer import ArtifactWriter
from esc_cli.interop.minari_io import (
    DONE,
    LABELS,
    MAX_DOMAINS,
    WRITE_ROWS,
    minari_root,
    parse_id,
    require_minari,
    using_root,
)
from esc_cli.pretrain.collect import ARRAYS, create_store
from esc_cli.pretrain.networks import CATEGORIES, CHANNELS


def views_of(space, dataset_id: str):
    """A function taking an episode's observations to its (T + 1, 7, 7, 3) uint8 views, or one
    line refusing a dataset whose observations are not MiniGrid views."""
    import gymnasium as gym

    def is_view(s) -> bool:
        return isinstance(s, gym.spaces.Box) and tuple(s.shape) == OBS_SHAPE and (
            s.dtype == np.uint8)

    if is_view(space):
        return lambda observations: observations
    if isinstance(space, gym.spaces.Dict) and is_view(space.spaces.get("image")):
        return lambda observations: observations["image"]
    raise EscError(f"{dataset_id}: observations are {_short(space)}, not MiniGrid's 7x7x3 views "
                   "(a uint8 Box of shape (7, 7, 3), or the 'image' of a Dict observation); "
                   "esc imports MiniGrid datasets only")


def _short(space) -> str:
    text = " ".join(repr(space).split())
    return text if len(text) <= 120 else text[:117] + "..."


def check_views(views: np.ndarray, episode: int, dataset_id: str) -> None:
    """Refuse cell values MiniGrid never produces (they are not MiniGrid views)."""
    for c, (name, k) in enumerate(zip(CHANNELS, CATEGORIES, strict=True)):
        high = int(views[..., c].max(initial=0))
        if high >= k:
            raise EscError(f"{dataset_id}: episode {episode} has {name} value {high} (MiniGrid's "
                           f"are 0..{k - 1}), so its observations are not MiniGrid views; esc "
                           "imports MiniGrid datasets only")


@dataclass
class Scan:
    """What the first pass over a Minari dataset found."""

    lengths: list[int]  # steps of every episode, in order
    kept: list[int]  # indices of the episodes to import
    done_steps: int = 0
    done_episodes: int = 0


def scan(dataset, views, dataset_id: str, drop_done: bool) -> Scan:
    """Check every episode (shapes, view values, actions) before anything is written."""
    result = Scan([], [])
    for i, episode in enumerate(dataset.iterate_episodes()):
        obs = np.asarray(views(episode.observations))
        actions = np.asarray(episode.actions)
        steps = len(actions)
        if obs.shape != (steps + 1, *OBS_SHAPE) or steps < 1:
            raise EscError(f"{dataset_id}: episode {i} has {steps} actions and observations of "
                           f"shape {obs.shape}; a Minari episode has T + 1 views of "
                           f"{OBS_SHAPE} for its T >= 1 actions")
        check_views(obs, i, dataset_id)
        if actions.ndim != 1 or not np.issubdtype(actions.dtype, np.integer):
            raise EscError(f"{dataset_id}: actions of shape {actions.shape} and dtype "
                           f"{actions.dtype}; esc needs one integer action a step")
        bad = actions[(actions < 0) | (actions > DONE)]
        if len(bad):
            raise EscError(f"{dataset_id}: episode {i} has action {int(bad[0])}, outside "
                           f"MiniGrid's 0..{DONE}; esc imports MiniGrid datasets only")
        done = int((actions == DONE).sum())
        result.lengths.append(steps)
        if done:
            result.done_steps += done
            result.done_episodes += 1
            if drop_done:
                continue
        result.kept.append(i)
    if result.done_steps and not drop_done:
        raise EscError(
            f"{dataset_id}: {result.done_steps} steps in {result.done_episodes} of "
            f"{len(result.lengths)} episodes take action {DONE} (MiniGrid's done), which esc's "
            "6 actions (left, right, forward, pickup, drop, toggle) do not have; pass "
            "--drop-done to leave those episodes out")
    if not result.kept:
        raise EscError(f"{dataset_id}: every episode takes action {DONE} (MiniGrid's done), "
                       "so --drop-done leaves nothing to import")
    return result


def esc_layout(dataset, found: Scan) -> tuple[np.ndarray, np.ndarray] | None:
    """(domain, esc episode) of every kept episode when they are an esc export's, in domain
    order with the same number of rows in every domain; None otherwise."""
    if "esc_dataset_id" not in dataset.storage.metadata:
        return None
    metas = list(dataset.storage.get_episode_metadata(found.kept))
    if not all("domain" in m and "esc_episode" in m for m in metas):
        return None
    domain = np.array([int(m["domain"]) for m in metas])
    episode = np.array([int(m["esc_episode"]) for m in metas])
    lengths = np.array([found.lengths[i] for i in found.kept])
    if np.any(np.diff(domain) < 0) or set(domain.tolist()) != set(range(domain.max() + 1)):
        return None
    rows = np.bincount(domain, weights=lengths)
    return (domain, episode) if np.all(rows == rows[0]) else None


def source_hash(data_path: Path) -> str:
    """blake2b of the Minari dataset's data files (its metadata.json aside, which Minari
    rewrites), so the import's id follows the content, not only the name."""
    digest = hashlib.blake2b(digest_size=32)
    for file in sorted(p for p in data_path.rglob("*") if p.is_file()):
        if file.name == "metadata.json":
            continue
        digest.update(file.relative_to(data_path).as_posix().encode())
        with file.open("rb") as handle:
            while block := handle.read(1 << 20):
                digest.update(block)
    return digest.hexdigest()


def import_minari(dataset_id: str, out: Path | None = None, minari_path: Path | None = None,
                  domain_labels: str = "auto", drop_done: bool = False, force: bool = False,
                  quiet: bool = False) -> tuple[Artifact, bool]:
    """Turn the local Minari dataset ``dataset_id`` into a dataset artifact; returns it and
    whether it was already there (skipped)."""
    minari = require_minari()
    if domain_labels not in LABELS:
        raise EscError(f"--domain-labels {domain_labels}: must be one of {', '.join(LABELS)}")
    _, _, version = parse_id(dataset_id)
    root = minari_root(minari_path)
    data_path = root / dataset_id / "data"
    if not (data_path / "metadata.json").is_file():
        raise EscError(_not_here(minari, dataset_id, root))
    with using_root(root):
        dataset, views = _open_minigrid(minari, dataset_id, data_path)
        found = scan(dataset, views, dataset_id, drop_done)
        labels, domain_of, episode_of, per_domain = _labels(dataset, found, domain_labels,
                                                            dataset_id)
        metadata = dataset.storage.metadata
        lengths = [found.lengths[i] for i in found.kept]
        n = int(sum(lengths))
        n_domains = int(domain_of.max()) + 1
        config = {
            "source": "minari", "minari_id": dataset_id, "minari_dataset_version": version,
            "minari_version": str(metadata.get("minari_version")),
            "source_blake2b": source_hash(data_path),
            "domain_labels": labels, "domains": n_domains, "samples_per_domain": per_domain,
            "episodes": len(found.kept), "samples": n,
            "dropped_done_episodes": len(found.lengths) - len(found.kept),
            "esc_dataset_id": metadata.get("esc_dataset_id"),
        }
        writer = ArtifactWriter("dataset", config, out=out, force=force,
                                runtime={"minari_path": str(root), "drop_done": drop_done})
        if (existing := writer.existing()) is not None:
            return existing, True
        specs = (metadata.get("esc_domains") or []) if labels == "esc" else []
        partial = writer.begin()
        t0 = time.perf_counter()
        group = create_store(partial / "data.zarr", n, {
            "samples_per_domain": per_domain, "n_domains": n_domains,
            "episode_length": max(lengths), "domains": specs, "minari_id": dataset_id})
        with progress(quiet) as bar:
            task = bar.add_task("import minari", total=n, status=dataset_id)
            _write_rows(group, dataset, views, found.kept, domain_of, episode_of,
                        lambda k: bar.advance(task, k))
        seconds = time.perf_counter() - t0
    stored = dir_bytes(partial / "data.zarr")
    writer.metrics = {"samples": n, "episodes": len(found.kept), "seconds": round(seconds, 3),
                      "samples_per_s": round(n / seconds, 1) if seconds > 0 else None,
                      "stored_bytes": stored, "bytes_per_sample": round(stored / n, 3),
                      "done_steps_dropped": found.done_steps if drop_done else 0}
    writer.shapes = {name: [n, *shape] for name, (shape, _) in ARRAYS.items()}
    writer.dtypes = {name: dtype for name, (_, dtype) in ARRAYS.items()}
    writer.extra = {"domains": specs,
                    "minari": {"id": dataset_id, "version": version,
                               "minari_version": config["minari_version"],
                               "total_episodes": len(found.lengths)}}
    return writer.commit(), False


def _open_minigrid(minari, dataset_id: str, data_path: Path):
    """The Minari dataset and its view space, refused unless it is a MiniGrid dataset."""
    try:
        dataset = minari.load_dataset(dataset_id)
    except Exception as err:  # noqa: BLE001 - any failure: Minari cannot read it
        raise EscError(f"{dataset_id}: Minari cannot read the dataset at {data_path} "
                       f"({err})") from None
    views = views_of(dataset.observation_space, dataset_id)
    if not _discrete_from_zero(dataset.action_space):
        raise EscError(f"{dataset_id}: actions are {_short(dataset.action_space)}, not "
                       "MiniGrid's discrete actions 0..6; esc imports MiniGrid datasets only")
    return dataset, views


def _discrete_from_zero(space) -> bool:
    import gymnasium as gym

    return isinstance(space, gym.spaces.Discrete) and int(space.start) == 0


def _not_here(minari, dataset_id: str, root: Path) -> str:
    there = ""
    if root.is_dir():
        with using_root(root):
            ids = sorted(minari.list_local_datasets())
        if ids:
            shown = ", ".join(ids[:5]) + (f" and {len(ids) - 5} more" if len(ids) > 5 else "")
            there = f" (there: {shown})"
    return (f"{dataset_id}: no such Minari dataset under {root}{there}; esc downloads nothing: "
            f"fetch it first (minari download {dataset_id}) or point --minari-path at where it "
            "is")


def _labels(dataset, found: Scan, requested: str, dataset_id: str):
    """(labels, domain (E,), episode (E,), rows per domain) of the kept episodes."""
    lengths = np.array([found.lengths[i] for i in found.kept])
    e = len(found.kept)
    if requested in ("auto", "esc"):
        layout = esc_layout(dataset, found)
        if layout is not None:
            domain, episode = layout
            return "esc", domain, episode, int(lengths.sum()) // (int(domain.max()) + 1)
        if requested == "esc":
            raise EscError(f"{dataset_id}: its episodes do not carry esc's domains in the same "
                           "number of rows each (it is not an esc export, or episodes were "
                           "left out); use --domain-labels one or episode")
    if requested == "episode":
        if lengths.min() != lengths.max():
            raise EscError(f"{dataset_id}: episodes last {lengths.min()} to {lengths.max()} "
                           "steps, but with one domain per episode every domain needs the same "
                           "number of rows; use --domain-labels one")
        if e > MAX_DOMAINS:
            raise EscError(f"{dataset_id}: {e} episodes are more domains than esc stores "
                           f"({MAX_DOMAINS}); use --domain-labels one")
        return "episode", np.arange(e), np.zeros(e, np.int64), int(lengths[0])
    return "one", np.zeros(e, np.int64), np.arange(e), int(lengths.sum())


def _write_rows(group, dataset, views, kept: list[int], domain_of, episode_of, advance) -> None:
    """Pass two: the kept episodes' rows into the zarr arrays, WRITE_ROWS at a time."""
    arrays = {name: group[name] for name in ARRAYS}
    block: dict[str, list] = {name: [] for name in ARRAYS}
    start, held = 0, 0

    def flush():
        nonlocal start, held
        if held:
            for name, parts in block.items():
                arrays[name][start:start + held] = np.concatenate(parts)
                parts.clear()
            advance(held)
            start, held = start + held, 0

    for j, episode in enumerate(dataset.iterate_episodes(kept)):
        obs = np.asarray(views(episode.observations), np.uint8)  # (T + 1, 7, 7, 3)
        steps = len(episode.actions)
        block["obs"].append(obs[:-1])
        block["next_obs"].append(obs[1:])
        block["action"].append(np.asarray(episode.actions).astype(np.uint8))
        block["domain"].append(np.full(steps, domain_of[j], np.int16))
        block["episode"].append(np.full(steps, episode_of[j], np.int32))
        block["step"].append(np.arange(steps, dtype=np.int32))
        block["terminated"].append(np.asarray(episode.terminations, bool))
        block["truncated"].append(np.asarray(episode.truncations, bool))
        held += steps
        if held >= WRITE_ROWS:
            flush()
    flush()
