"""What integrity costs: the checks on open (sizes, id) against the full re-hash of esc verify.

    python benchmarks/integrity.py --dataset DS [--repeats 20]

The README measures it on `esc collect --domains 150 --samples-per-domain 10000`. The
reference is reading every byte of the artifact (``cat`` speed): the full hash costs about
that, the open-time checks a small part of it.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from esc_cli.base.artifacts import data_files, open_artifact
from esc_cli.base.verify import verify


def best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def read_all(root: Path) -> int:
    total = 0
    for name in data_files(root):
        with (root / name).open("rb") as file:
            while block := file.read(1 << 20):
                total += len(block)
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True, type=Path)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    art = open_artifact(args.dataset)
    files = len(art.manifest.get("files", {}))
    size = sum(entry["bytes"] for entry in art.manifest.get("files", {}).values())
    on_open = best(lambda: open_artifact(args.dataset), args.repeats)
    full = best(lambda: verify(args.dataset), 3)
    raw = best(lambda: read_all(args.dataset), 3)
    print(f"{args.dataset}: {files} files, {size / 1e6:.1f} MB")
    print(f"checks on open (sizes + id): {on_open * 1e3:.1f} ms")
    print(f"esc verify (blake2b of every file): {full:.2f} s "
          f"({size / full / 1e6:.0f} MB/s; {full / on_open:.0f}x the open checks)")
    print(f"reading every byte, no hash: {raw:.2f} s (verify takes {full / raw:.1f}x that)")
    print(json.dumps({"files": files, "bytes": size, "open_s": on_open, "verify_s": full,
                      "read_s": raw}))


if __name__ == "__main__":
    main()
