"""Copy a pre-training run's vae, sf and set into pretrained/<name>/ for the repository.

    python examples/ship_pretrained.py artifacts/pipeline-paper paper
    python examples/ship_pretrained.py --in-place pretrained/paper-adv/sf pretrained/paper-adv/set

The pieces are copied whole (weights, TensorBoard files, manifests); in each manifest the
inputs' absolute paths (this machine's) are dropped, so lineage goes by the relative path
alone, the id still checked, wherever a checkout lies. Ids and file hashes are unchanged
(neither covers paths); the copies are verified after. ``--in-place`` does the same to
pieces already trained where they ship (their relative paths are right as they stand).
"""

import argparse
import json
import shutil
from pathlib import Path

from esc_cli.base.artifacts import relpath_target
from esc_cli.base.verify import verify_one

KINDS = ("vae", "sf", "set")


def ship(source: Path, name: str) -> Path:
    """Copy source/{vae,sf,set} to pretrained/<name>/, drop the inputs' paths, verify."""
    target = Path("pretrained") / name
    for kind in KINDS:
        shutil.rmtree(target / kind, ignore_errors=True)
        shutil.copytree(source / kind, target / kind)
        drop_input_paths(target / kind)
    return target


def drop_input_paths(piece: Path) -> None:
    """Drop this machine's absolute input paths from the piece's manifest, then verify it."""
    manifest_path = piece / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    checkout = Path.cwd().absolute()
    for name, ref in manifest["inputs"].items():
        # without its path, no checkout would find an input whose relpath leads out of it
        if not relpath_target(piece, ref["relpath"]).is_relative_to(checkout):
            raise SystemExit(f"{piece}: its {name}'s relative path {ref['relpath']} leaves "
                             f"{checkout}; put the {name} (or a link to it) inside the "
                             "checkout, and rebuild or set the relpath by hand")
        ref.pop("path", None)
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    if not verify_one(piece).ok:
        raise SystemExit(f"{piece}: verify failed after dropping its input paths")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, nargs="?",
                        help="a pipeline directory holding vae/, sf/, set/")
    parser.add_argument("name", nargs="?", help="the folder under pretrained/ to write")
    parser.add_argument("--in-place", nargs="+", type=Path, metavar="PIECE",
                        help="pieces already where they ship: only drop their input paths")
    args = parser.parse_args()
    if args.in_place:
        for piece in args.in_place:
            if not (piece / "manifest.json").is_file():
                parser.error(f"{piece}: no complete artifact here")
            drop_input_paths(piece)
            print(f"{piece}: input paths dropped, verified")
        return
    if args.source is None or args.name is None:
        parser.error("pass SOURCE NAME, or --in-place PIECE...")
    missing = [kind for kind in KINDS if not (args.source / kind / "manifest.json").is_file()]
    if missing:
        parser.error(f"{args.source}: no complete {', '.join(missing)} here; pass the --out "
                     "directory of an `esc pipeline` run")
    target = ship(args.source, args.name)
    size = sum(f.stat().st_size for f in target.rglob("*") if f.is_file())
    print(f"{target}: vae, sf, set, {size / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
