"""A finished run without its weights: the manifest and its curves, small enough for git.

A 16-seed run's ``model.safetensors`` is 13-18 MB; its curves are 10 kB, and they are all
``esc eval`` reads (``curves.csv``, and ``curves-eps<e>.csv`` for each further evaluation
epsilon). The kept run gets the run's manifest with the same id (config and inputs are
unchanged), ``files`` and ``bytes`` listing only what was kept, and ``runtime.weights``
false; ``esc verify`` and ``esc eval`` accept it. This is how finished runs outlive a
checkout whose ``artifacts/`` is not kept (``esc study`` keeps every run it finishes).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from esc_cli.base.artifacts import EscError, dir_bytes, file_list, open_artifact

KEPT = ("curves.csv",)


def keep_curves(run_path: Path, dest: Path) -> Path:
    """Copy the complete run at ``run_path`` to ``dest`` without its weights; ``dest`` must
    not exist. Written into ``.<dest>.partial`` and renamed, so a kept run is whole or absent."""
    run = open_artifact(run_path, kind="run")  # complete and intact, or refused
    dest = Path(dest)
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
