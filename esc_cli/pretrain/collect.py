"""`esc collect`: reward-free, uniform-random experience in the pre-training domains.

Each domain is one task for a worker process. A worker steps its domain's env with a
uniform random policy over the 6 actions, episodes of fixed length resetting within the
domain, and sends blocks of samples to the main process, which writes them into the zarr
store at the domain's rows. Memory stays bounded (a few blocks in flight, whatever
``--samples-per-domain``). Every domain has its own seeds, so the arrays are the same
byte for byte whatever ``--workers``. Finished domains are listed in the partial
directory, so the same command after an interrupt resumes with the unfinished ones.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue as queue_lib
import time
from dataclasses import asdict
from pathlib import Path

import zarr
from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec

from esc_cli.base import stopping
from esc_cli.base.artifacts import Artifact, EscError, dir_bytes
from esc_cli.base.console import progress
from esc_cli.base.raysession import check_backend, import_ray
from esc_cli.base.writer import ArtifactWriter
from esc_cli.pretrain.domains import make_domains
from esc_cli.pretrain.raycollect import collect_domains
from esc_cli.pretrain.rollout import ARRAYS, BLOCK, CollectConfig, domain_samples  # noqa: F401

CHUNK = 16384  # rows per zarr chunk
DONE_FILE = "domains_done.json"


def _worker(specs: list[dict], config: CollectConfig, tasks, results) -> None:
    stopping.worker_defaults()  # the parent stops us with SIGTERM; Ctrl-C is the parent's
    while (d := tasks.get()) is not None:
        for start, block in domain_samples(specs[d], config):
            results.put((d, start, block))
        results.put((d, None, None))


def create_store(path: Path, n: int, attrs: dict) -> zarr.Group:
    """A new ``data.zarr`` of ``n`` rows of every array in :data:`ARRAYS` (the layout every
    dataset artifact has, collected or imported), with ``attrs`` on the group."""
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    for name, (shape, dtype) in ARRAYS.items():
        group.create_array(
            name,
            shape=(n, *shape),
            chunks=(min(CHUNK, n), *shape),
            dtype=dtype,
            # crc32c after compression: a damaged chunk fails the moment it is read
            compressors=[BloscCodec(cname="zstd", clevel=3, shuffle=BloscShuffle.shuffle),
                         Crc32cCodec()],
            fill_value=0,
        )
    group.attrs.update(attrs)
    return group


def _create_store(path: Path, config: CollectConfig, specs: list[dict]) -> zarr.Group:
    return create_store(path, config.samples, {
        "samples_per_domain": config.samples_per_domain, "n_domains": config.domains,
        "episode_length": config.episode_length, "domains": specs})


def _read_done(partial: Path) -> set[int]:
    try:
        return set(json.loads((partial / DONE_FILE).read_text()))
    except (OSError, json.JSONDecodeError):
        return set()


def _write_done(partial: Path, done: set[int]) -> None:
    tmp = partial / (DONE_FILE + ".tmp")
    tmp.write_text(json.dumps(sorted(done)))
    os.replace(tmp, partial / DONE_FILE)


def collect(
    config: CollectConfig,
    workers: int = 1,
    out: Path | None = None,
    force: bool = False,
    quiet: bool = False,
    backend: str = "local",
    ray_address: str | None = None,
) -> tuple[Artifact, bool]:
    """Run the stage; returns the artifact and whether it already existed (skipped).

    ``backend="ray"``: the domains are Ray tasks (:mod:`esc_cli.runners.raybackend`), on the
    cluster at ``ray_address`` or a local instance of ``workers`` CPUs; the same arrays.
    """
    config.validate()
    if workers < 1:
        raise EscError(f"--workers {workers}: must be at least 1")
    check_backend(backend)
    if backend == "ray":
        import_ray()  # before anything is written: one line naming the extra
    writer = ArtifactWriter("dataset", asdict(config), out=out, force=force,
                            runtime={"workers": workers, "backend": backend})
    existing = writer.existing()
    if existing is not None:
        return existing, True
    specs = make_domains(config.seed, config.domains)
    resuming = writer.resumable() and not force
    partial = writer.begin()
    store_path = partial / "data.zarr"
    done = _read_done(partial) if resuming and store_path.exists() else set()
    group = zarr.open_group(str(store_path), mode="r+") if done else _create_store(
        store_path, config, specs
    )
    todo = [d for d in range(config.domains) if d not in done]
    t0 = time.perf_counter()
    with progress(quiet) as bar:
        task = bar.add_task("collect", total=len(todo) * config.samples_per_domain,
                            status=f"{len(done)} domains resumed")
        _collect_domains(specs, config, todo, group, done, partial, workers, backend,
                         ray_address, lambda n: bar.advance(task, n))
    seconds = time.perf_counter() - t0
    collected = len(todo) * config.samples_per_domain
    stored = dir_bytes(store_path)
    writer.metrics = {
        "samples": config.samples,
        "samples_collected_this_run": collected,
        "seconds": round(seconds, 3),
        "samples_per_s": round(collected / seconds, 1) if seconds > 0 else None,
        "stored_bytes": stored,
        "bytes_per_sample": round(stored / config.samples, 3),
        "domains_resumed": config.domains - len(todo),
    }
    writer.shapes = {name: [config.samples, *shape] for name, (shape, _) in ARRAYS.items()}
    writer.dtypes = {name: dtype for name, (_, dtype) in ARRAYS.items()}
    writer.extra = {"domains": specs}
    (partial / DONE_FILE).unlink(missing_ok=True)
    return writer.commit(), False


def _collect_domains(specs, config: CollectConfig, todo: list[int], group, done: set,
                     partial: Path, workers: int, backend: str, ray_address: str | None,
                     advance) -> None:
    """Collect domains ``todo`` into the store, as Ray tasks, in this process or in a pool
    of ``workers``; each domain is marked done (resumable) once all its rows are written."""
    S = config.samples_per_domain
    arrays = {name: group[name] for name in ARRAYS}

    def write(d: int, start: int, block: dict) -> None:
        rows = slice(d * S + start, d * S + start + len(block["action"]))
        for name, values in block.items():
            arrays[name][rows] = values

    def domain_done(d: int) -> None:
        done.add(d)
        _write_done(partial, done)

    if backend == "ray":
        collect_domains(specs, config, todo, partial / "data.zarr", domain_done, advance,
                        ray_address, workers)
    elif workers == 1 or len(todo) <= 1:
        for d in todo:
            for start, block in domain_samples(specs[d], config):
                write(d, start, block)
                advance(len(block["action"]))
            domain_done(d)
    else:
        _run_pool(specs, config, todo, min(workers, len(todo)), write, done, partial, advance)


def _run_pool(specs, config, todo, workers, write, done, partial, advance) -> None:
    ctx = mp.get_context("fork")
    tasks = ctx.Queue()
    for d in [*todo, *[None] * workers]:  # one stop sign per worker
        tasks.put(d)
    results = ctx.Queue(maxsize=4 * workers)
    procs = [ctx.Process(target=_worker, args=(specs, config, tasks, results), daemon=True)
             for _ in range(workers)]
    for p in procs:
        p.start()
    remaining = set(todo)
    try:
        while remaining:
            try:
                d, start, block = results.get(timeout=5)
            except queue_lib.Empty:
                if not any(p.is_alive() for p in procs):
                    raise EscError("collect: a worker process died; rerun to resume") from None
                continue
            stopping.check()
            if start is None:
                remaining.discard(d)
                done.add(d)
                _write_done(partial, done)
            else:
                write(d, start, block)
                advance(len(block["action"]))
    finally:  # also on SIGTERM / SIGINT (esc_cli.base.stopping): no worker outlives the stage
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()
        results.cancel_join_thread()  # blocks left in the queue must not hold up the exit
        tasks.cancel_join_thread()
