"""``esc collect --backend ray``: each domain is one Ray task; one writer actor, on the
driver's node, writes the blocks into the zarr store (a chunk may hold the rows of two
domains, so one writer keeps writes to it in order). Every domain has its own seeds, so the
arrays are byte-identical to ``--backend local`` whatever the number of workers."""

from __future__ import annotations

from pathlib import Path

from esc_cli.base.raysession import MAX_RETRIES, need, ray_session, wait_all
from esc_cli.pretrain.rollout import ARRAYS, domain_samples


class StoreWriter:
    """The one actor that writes blocks into the dataset's zarr store."""

    def __init__(self, store_path: str, samples_per_domain: int):
        import zarr


        group = zarr.open_group(store_path, mode="r+")
        self.arrays = {name: group[name] for name in ARRAYS}
        self.samples_per_domain = samples_per_domain
        self.written = 0

    def write(self, domain: int, start: int, block: dict) -> None:
        rows = slice(domain * self.samples_per_domain + start,
                     domain * self.samples_per_domain + start + len(block["action"]))
        for name, values in block.items():
            self.arrays[name][rows] = values
        self.written += len(block["action"])

    def samples_written(self) -> int:
        return self.written


def _collect_domain(spec: dict, config, writer, store_path: str) -> int:
    """A Ray task: one domain's samples, sent block by block to the writer (two in flight)."""
    import ray


    need(Path(store_path))
    in_flight = []
    for start, block in domain_samples(spec, config):
        in_flight.append(writer.write.remote(spec["domain"], start, block))
        if len(in_flight) > 2:
            ray.get(in_flight.pop(0))
    ray.get(in_flight)
    return spec["domain"]


def collect_domains(specs: list[dict], config, todo: list[int], store_path: Path, on_done,
                    advance, address: str | None = None, workers: int | None = None) -> None:
    """Run ``todo``'s domains as Ray tasks; ``on_done(d)`` as each is written, ``advance(n)``
    with the samples written since last time."""
    with ray_session(address, num_cpus=workers) as ray:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(),
                                              soft=False)
        writer = ray.remote(num_cpus=0)(StoreWriter).options(scheduling_strategy=here).remote(
            str(store_path.resolve()), config.samples_per_domain)
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_collect_domain)
        refs = {task.remote(specs[d], config, writer, str(store_path.resolve())): d
                for d in todo}
        seen = [0]

        def poll() -> None:
            written = ray.get(writer.samples_written.remote())
            advance(written - seen[0])
            seen[0] = written

        wait_all(ray, refs, lambda d, _: on_done(d), poll)
        poll()
