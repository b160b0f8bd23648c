"""esc export/import minari: speed and size on a collected dataset, against esc's own store.

    python benchmarks/minari_roundtrip.py [--domains 10] [--samples-per-domain 10000]

Collects a dataset (not timed), exports it to a fresh Minari root, loads it with
``minari.load_dataset`` and iterates every episode, imports it back, and checks the round
trip byte for byte. Reports samples/s of each step and bytes per sample of esc's zarr store
(Blosc/zstd) beside Minari's HDF5 (uncompressed raw views). Everything lives in a temporary
directory.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr

from esc_cli.base.artifacts import dir_bytes
from esc_cli.interop.minari_export import export_minari
from esc_cli.interop.minari_import import import_minari
from esc_cli.interop.minari_io import require_minari, using_root
from esc_cli.pretrain.collect import ARRAYS, CollectConfig, collect


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domains", type=int, default=10)
    parser.add_argument("--samples-per-domain", type=int, default=10_000)
    args = parser.parse_args()
    minari = require_minari()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ds, _ = collect(CollectConfig(domains=args.domains,
                                      samples_per_domain=args.samples_per_domain),
                        workers=2, out=tmp / "ds", quiet=True)
        n = args.domains * args.samples_per_domain
        root = tmp / "minari"
        t0 = time.perf_counter()
        exported = export_minari(ds.path, "bench/random-v0", minari_path=root, quiet=True)
        t_export = time.perf_counter() - t0
        t0 = time.perf_counter()
        with using_root(root):
            steps = sum(len(e) for e in minari.load_dataset("bench/random-v0"))
        t_iterate = time.perf_counter() - t0
        assert steps == n
        t0 = time.perf_counter()
        back, _ = import_minari("bench/random-v0", out=tmp / "back", minari_path=root,
                                quiet=True)
        t_import = time.perf_counter() - t0
        a = zarr.open_group(str(ds.path / "data.zarr"), mode="r")
        b = zarr.open_group(str(back.path / "data.zarr"), mode="r")
        identical = all(np.array_equal(a[k][:], b[k][:]) for k in ARRAYS)
        print(json.dumps({
            "samples": n, "episodes": exported.episodes,
            "export_samples_per_s": round(n / t_export), "export_seconds": round(t_export, 2),
            "load_and_iterate_samples_per_s": round(n / t_iterate),
            "import_samples_per_s": round(n / t_import), "import_seconds": round(t_import, 2),
            "esc_bytes_per_sample": round(dir_bytes(ds.path / "data.zarr") / n, 2),
            "minari_bytes_per_sample": round(exported.bytes / n, 2),
            "round_trip_identical": identical,
        }), flush=True)


if __name__ == "__main__":
    main()
