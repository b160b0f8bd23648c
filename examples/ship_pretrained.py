"""Copy a pre-training run's vae, sf and set into pretrained/<name>/ for the repository.

    python examples/ship_pretrained.py artifacts/pipeline-paper paper

The pieces are copied whole (weights, TensorBoard files, manifests); in each manifest the
inputs' absolute paths (this machine's) are dropped, so lineage goes by the relative path
alone, the id still checked, wherever a checkout lies. Ids and file hashes are unchanged
(neither covers paths); the copies are verified after.
"""

import argparse
import json
import shutil
from pathlib import Path

from esc_cli.base.verify import verify_one

KINDS = ("vae", "sf", "set")


def ship(source: Path, name: str) -> Path:
    """Copy source/{vae,sf,set} to pretrained/<name>/, drop the inputs' paths, verify."""
    target = Path("pretrained") / name
    for kind in KINDS:
        shutil.rmtree(target / kind, ignore_errors=True)
        shutil.copytree(source / kind, target / kind)
        manifest_path = target / kind / "manifest.json"
        manifest = json.loads(manifest_path.read_text())
        for ref in manifest["inputs"].values():
            ref.pop("path", None)
        manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
        if not verify_one(target / kind).ok:
            raise SystemExit(f"{target / kind}: verify failed after the copy")
    return target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="a pipeline directory holding vae/, sf/, set/")
    parser.add_argument("name", help="the folder under pretrained/ to write")
    args = parser.parse_args()
    missing = [kind for kind in KINDS if not (args.source / kind / "manifest.json").is_file()]
    if missing:
        parser.error(f"{args.source}: no complete {', '.join(missing)} here; pass the --out "
                     "directory of an `esc pipeline` run")
    target = ship(args.source, args.name)
    size = sum(f.stat().st_size for f in target.rglob("*") if f.is_file())
    print(f"{target}: vae, sf, set, {size / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
