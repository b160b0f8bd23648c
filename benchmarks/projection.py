"""Lookups/s of the projection operator Π at N prototypes, by batch size (finetune's use).

    python benchmarks/projection.py [--n 10000] [--d 32] [--threads 2] [--device cpu]

Prototypes and psi are random normal vectors (the cost does not depend on the values).
Batch sizes 1, 16, 256 are finetune's (one env step, a few seeds side by side, a replay
mini-batch); the large batches measure the throughput of the assignment pass of build-set,
also for several row-block sizes, against torch.cdist + argmin as the plain reference.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from esc_cli.pretrain import projection as projection_module
from esc_cli.pretrain.projection import Projection


def rate(fn, batch: int, seconds: float, sync) -> float:
    fn()  # warm up
    sync()
    calls, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        fn()
        calls += 1
    sync()
    return calls * batch / (time.perf_counter() - t0 if elapsed else 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--d", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seconds", type=float, default=2.0, help="per measurement")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    gen = torch.Generator().manual_seed(0)
    prototypes = torch.randn(args.n, args.d, generator=gen)
    projection = Projection(prototypes, device=dev)
    results = {"n": args.n, "d": args.d, "threads": args.threads, "device": str(dev),
               "lookups_per_s": {}, "cdist_lookups_per_s": {}, "block_rows": {}}
    for batch in (1, 16, 256, 4096, 65536):
        psi = torch.randn(batch, args.d, generator=gen).to(dev)
        ours = rate(lambda psi=psi: projection.nearest(psi), batch, args.seconds, sync)
        ref = rate(lambda psi=psi: torch.cdist(psi, projection.prototypes).argmin(1), batch,
                   args.seconds, sync)
        results["lookups_per_s"][batch] = round(ours)
        results["cdist_lookups_per_s"][batch] = round(ref)
        print(f"batch {batch:>6}: {ours:>12,.0f} lookups/s  ({batch / ours * 1e3:.3f} ms a "
              f"call); torch.cdist+argmin {ref:>12,.0f}/s", flush=True)
    psi = torch.randn(65536, args.d, generator=gen).to(dev)
    default = projection_module.BLOCK_ROWS
    for rows in (64, 128, 256, 512, 1024, 4096):
        projection_module.BLOCK_ROWS = rows
        r = rate(lambda: projection.nearest_index(psi), len(psi), args.seconds, sync)
        results["block_rows"][rows] = round(r)
        print(f"block of {rows:>5} rows, batch 65536: {r:>12,.0f} lookups/s", flush=True)
    projection_module.BLOCK_ROWS = default
    print(json.dumps(results))


if __name__ == "__main__":
    main()
