"""``esc verify``: re-hash every file of an artifact (and, on request, its lineage) against
its manifest's ``files``; ``--verify-inputs`` does the same for a stage's inputs before it
starts. The cheap checks (sizes, the id against the config) are
:func:`esc_cli.base.artifacts.open_artifact`'s."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from esc_cli.base.artifacts import (
    HASH,
    MANIFEST,
    REBUILD,
    EscError,
    damaged,
    data_files,
    expected_id,
    file_hash,
    input_paths,
    lineage_paths,
    listed_files,
    read_manifest,
)


@dataclass
class Verified:
    """What ``esc verify`` found for one artifact: one row per file."""

    path: Path
    kind: str
    id: str
    rows: list[tuple[str, str]]  # (file, ok | missing | changed | unexpected | edited)

    @property
    def ok(self) -> bool:
        return all(status == "ok" for _, status in self.rows)

    def as_json(self) -> dict:
        return {"path": str(self.path), "kind": self.kind, "id": self.id, "ok": self.ok,
                "files": {name: status for name, status in self.rows}}


def verify_one(path: Path) -> Verified:
    """Re-hash every file of the artifact at ``path`` against its manifest's ``files``."""
    path = Path(path)
    manifest = read_manifest(path) if path.is_dir() else None
    if manifest is None or not {"kind", "id", "config"} <= set(manifest):
        raise EscError(f"{path}: has no readable manifest.json; pass an artifact directory")
    if not listed_files(manifest):
        raise EscError(f"{path}: its manifest lists no files (written before esc recorded "
                       "hashes), so there is nothing to verify against; rebuild it to get them")
    rows = []
    if expected_id(manifest) != manifest["id"]:
        rows.append((MANIFEST, "edited"))
    listed = manifest["files"]
    for name, entry in listed.items():
        file = path / name
        if not file.is_file():
            rows.append((name, "missing"))
        elif file.stat().st_size != entry["bytes"] or file_hash(file) != entry[HASH]:
            rows.append((name, "changed"))
        else:
            rows.append((name, "ok"))
    rows += [(name, "unexpected") for name in data_files(path) if name not in listed]
    return Verified(path, manifest["kind"], manifest["id"], rows)


def verify(path: Path, inputs: bool = False) -> list[Verified]:
    """``path`` and, with ``inputs``, every artifact upstream of it, each once."""
    results: list[Verified] = []
    seen: set[str] = set()
    todo = [Path(path)]
    while todo:
        current = todo.pop(0)
        result = verify_one(current)
        if result.id in seen:
            continue
        seen.add(result.id)
        results.append(result)
        if inputs:
            manifest = read_manifest(current) or {}
            for ref in manifest.get("inputs", {}).values():
                found = input_paths(current, ref)
                if not found:
                    raise EscError(f"{current}: its input {ref['id'][:12]} is not at "
                                   f"{' or '.join(map(str, lineage_paths(current, ref)))}")
                todo.append(found[0])
    return results


def verify_inputs(paths: list[Path]) -> None:
    """``--verify-inputs``: the full hash of these artifacts and their lineage; EscError
    naming the first damaged file."""
    for path in paths:
        for result in verify(path, inputs=True):
            bad = [(name, status) for name, status in result.rows if status != "ok"]
            if bad:
                name, status = bad[0]
                more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
                raise damaged(result.path, f"{name} is {status}{more}",
                              REBUILD.get(result.kind, "build it again"))
