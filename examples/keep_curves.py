"""A finished run without its weights: the manifest and its curves, small enough for git.

    python examples/keep_curves.py RUN DEST

A 16-seed run's ``model.safetensors`` is 13-18 MB; its curves are 10 kB, and they are all
``esc eval`` reads (curves.csv, and curves-eps<e>.csv for each further evaluation
epsilon). DEST gets the run's manifest, with the same id (config and inputs are
unchanged), ``files`` and ``bytes`` listing only what was kept, and ``runtime.weights``
false; ``esc verify DEST`` and ``esc eval --runs DEST`` accept it. This is how finished
runs outlive a checkout whose ``artifacts/`` is not kept (docs/verdict/runs/).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from esc_cli.artifacts import EscError, dir_bytes, file_list, open_artifact

KEPT = ("curves.csv",)


def keep_curves(run_path: Path, dest: Path) -> Path:
    run = open_artifact(run_path, kind="run")  # complete and intact, or refused
    if dest.exists():
        raise EscError(f"{dest}: exists; choose another DEST or remove it")
    staging = dest.with_name(f".{dest.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    kept = [*KEPT, *(p.name for p in sorted(run.path.glob("curves-eps*.csv")))]
    for name in kept:
        shutil.copy2(run.path / name, staging / name)
    manifest = dict(run.manifest)
    manifest["runtime"] = {**manifest.get("runtime", {}), "weights": False}
    manifest["shapes"] = {k: v for k, v in manifest.get("shapes", {}).items() if k in kept}
    manifest["dtypes"] = {k: v for k, v in manifest.get("dtypes", {}).items() if k in kept}
    manifest["files"] = file_list(staging)
    manifest["bytes"] = dir_bytes(staging)
    (staging / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    staging.rename(dest)
    return dest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("dest", type=Path)
    args = parser.parse_args()
    try:
        print(keep_curves(args.run, args.dest))
    except EscError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
