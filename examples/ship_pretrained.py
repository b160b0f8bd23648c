"""Copy a pre-training run's vae, sf and set into pretrained/<name>/ for the repository.

    python examples/ship_pretrained.py artifacts/pipeline-paper paper

The pieces are copied whole (weights, TensorBoard files, manifests); in each manifest the
inputs' absolute paths (this machine's) are dropped, so lineage goes by the relative path
alone, the id still checked, wherever a checkout lies. Ids and file hashes are unchanged
(neither covers paths); the copies are verified after.
"""

import json
import shutil
import sys
from pathlib import Path

from esc_cli.base.artifacts import verify_one

source, name = Path(sys.argv[1]), sys.argv[2]
target = Path("pretrained") / name
for kind in ("vae", "sf", "set"):
    shutil.rmtree(target / kind, ignore_errors=True)
    shutil.copytree(source / kind, target / kind)
    manifest_path = target / kind / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    for ref in manifest["inputs"].values():
        ref.pop("path", None)
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    assert verify_one(target / kind).ok, f"{target / kind}: verify failed"
size = sum(f.stat().st_size for f in target.rglob("*") if f.is_file())
print(f"{target}: vae, sf, set, {size / 2**20:.1f} MiB")
