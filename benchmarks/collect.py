"""Collect's throughput (writes included) against a raw single-process MiniGrid loop.

    python benchmarks/collect.py [--domains 10] [--samples-per-domain 20000] [--workers 2]

The reference is the plain loop a researcher would write: the same domains, MiniGrid's own
``gen_obs``, uniform random actions, one process, nothing stored. Also reports collect's
peak memory at two --samples-per-domain sizes, to show it streams to disk.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from esc_cli.pretrain.collect import CollectConfig, collect
from esc_cli.pretrain.domains import DomainEnv, make_domains


def raw_loop(domains: int, steps_per_domain: int, episode_length: int) -> float:
    """Samples/s of a single-process random-action loop with MiniGrid's own observation."""
    rng = np.random.default_rng(0)
    specs = make_domains(0, domains)
    start = time.perf_counter()
    for spec in specs:
        env = DomainEnv(spec, max_steps=episode_length, fast_obs=False)
        env.reset(seed=0)
        for action in rng.integers(0, 6, size=steps_per_domain):
            _, _, terminated, truncated, _ = env.step(int(action))
            if terminated or truncated:
                env.reset()
    return domains * steps_per_domain / (time.perf_counter() - start)


def peak_memory_mib(samples_per_domain: int, workers: int) -> float:
    """Peak RSS (MiB) of the collect process and of its largest worker, run apart."""
    code = (
        "import resource, sys, tempfile, pathlib\n"
        "from esc_cli.pretrain.collect import CollectConfig, collect\n"
        "out = pathlib.Path(tempfile.mkdtemp()) / 'd'\n"
        f"collect(CollectConfig(domains=2, samples_per_domain={samples_per_domain}),"
        f" workers={workers}, out=out, quiet=True)\n"
        "me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss\n"
        "print(max(me, kids) / 1024)\n"
    )
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                check=True).stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domains", type=int, default=10)
    parser.add_argument("--samples-per-domain", type=int, default=20_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--raw-steps-per-domain", type=int, default=5_000)
    parser.add_argument("--skip-memory", action="store_true")
    args = parser.parse_args()

    raw = raw_loop(args.domains, args.raw_steps_per_domain, 100)
    config = CollectConfig(domains=args.domains, samples_per_domain=args.samples_per_domain)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        artifact, _ = collect(config, workers=args.workers, out=Path(tmp) / "d", quiet=True)
        wall = time.perf_counter() - start
    rate = config.samples / wall
    result = {
        "raw_minigrid_loop_samples_per_s": round(raw),
        "collect_samples_per_s": round(rate),
        "collect_workers": args.workers,
        "ratio": round(rate / raw, 2),
        "bytes_per_sample": artifact.metrics["bytes_per_sample"],
        "samples": config.samples,
    }
    if not args.skip_memory:
        for s in (20_000, 200_000):
            result[f"peak_rss_mib_at_{s}_per_domain"] = round(peak_memory_mib(s, args.workers), 1)
    print(json.dumps(result, indent=2))
    print(f"collect {rate:,.0f} samples/s vs raw MiniGrid loop {raw:,.0f} samples/s: "
          f"{rate / raw:.2f}x")


if __name__ == "__main__":
    main()
