"""The artifact store: one directory per artifact, a manifest beside the data.

Every stage reads its inputs with :func:`open_artifact` and writes its output through an
:class:`ArtifactWriter`. The writer fills a hidden *partial* sibling directory and renames
it into place only when the stage finishes, so an interrupted stage never leaves anything
that looks complete; ``manifest.json`` is the last file written and the mark of
completeness. A partial directory remembers the id it belongs to, so a rerun of the same
command can resume from it (collect's finished domains, a trainer's checkpoint).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from esc_cli import __version__

# Bump a kind's schema when the layout of what it stores changes.
SCHEMAS: dict[str, int] = {"dataset": 1, "vae": 1, "sf": 1, "set": 1, "run": 1, "report": 1,
                           "diagnosis": 1}
MANIFEST = "manifest.json"
PARTIAL_MARK = "partial.json"
DEFAULT_ROOT = Path("artifacts")


class EscError(Exception):
    """A user-facing error: the CLI prints its message as one line and exits non-zero."""


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def artifact_id(kind: str, config: dict, inputs: dict[str, str]) -> str:
    """Content id: a hash of kind, schema, the resolved config and the input ids."""
    payload = {"kind": kind, "schema": SCHEMAS[kind], "config": config, "inputs": inputs}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


def default_out(kind: str, id_: str, root: Path = DEFAULT_ROOT) -> Path:
    return root / kind / id_[:12]


def dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


@dataclass
class Artifact:
    """A complete artifact on disk."""

    path: Path
    manifest: dict

    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    @property
    def id(self) -> str:
        return self.manifest["id"]

    @property
    def config(self) -> dict:
        return self.manifest["config"]

    @property
    def metrics(self) -> dict:
        return self.manifest.get("metrics", {})

    @property
    def inputs(self) -> dict:
        return self.manifest.get("inputs", {})

    def input_artifact(self, kind: str) -> Artifact:
        """Open the input of ``kind`` this artifact was made from (lineage walk)."""
        if kind not in self.inputs:
            raise EscError(f"{self.path}: this {self.kind} artifact has no '{kind}' input")
        ref = self.inputs[kind]
        found = open_artifact(Path(ref["path"]), kind=kind)
        if found.id != ref["id"]:
            raise EscError(
                f"{ref['path']}: holds {kind} {found.id[:12]}, but {self.path} was made from "
                f"{ref['id'][:12]}; point it at the artifact it was built from"
            )
        return found


def read_manifest(path: Path) -> dict | None:
    try:
        return json.loads((path / MANIFEST).read_text())
    except (FileNotFoundError, NotADirectoryError):
        return None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise EscError(f"{path}: manifest.json is not valid JSON ({err})") from None


def open_artifact(path: Path | str, kind: str | None = None) -> Artifact:
    """Open a complete artifact, checking kind, schema and completeness."""
    path = Path(path)
    want = f"a {kind} artifact" if kind else "an artifact"
    if not path.exists():
        raise EscError(f"{path}: no such directory; pass the path of {want}")
    if not path.is_dir():
        raise EscError(f"{path}: is a file, not an artifact directory; pass {want}")
    manifest = read_manifest(path)
    if manifest is None:
        partial = "an unfinished stage (rerun it to finish)" if _partial_dir(path).exists() else (
            "not an artifact"
        )
        raise EscError(f"{path}: has no manifest.json, so it is {partial}; pass {want}")
    for key in ("kind", "schema", "id", "config"):
        if key not in manifest:
            raise EscError(f"{path}: manifest.json lacks '{key}'; the artifact is damaged")
    if kind is not None and manifest["kind"] != kind:
        raise EscError(f"{path}: is a {manifest['kind']} artifact, but {want} is needed here")
    expected = SCHEMAS.get(manifest["kind"])
    if expected is None:
        raise EscError(f"{path}: unknown artifact kind '{manifest['kind']}'")
    if manifest["schema"] != expected:
        raise EscError(
            f"{path}: {manifest['kind']} schema {manifest['schema']}, this esc reads schema "
            f"{expected}; rebuild it with this version"
        )
    return Artifact(path, manifest)


def _partial_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.partial"


@dataclass
class ArtifactWriter:
    """Writes one artifact atomically.

    ``config`` is hashed into the id; ``runtime`` (workers, device, ...) is recorded in the
    manifest but does not change the id, since it does not change the result.
    """

    kind: str
    config: dict
    inputs: dict[str, Artifact] = field(default_factory=dict)
    out: Path | None = None
    force: bool = False
    runtime: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.id = artifact_id(self.kind, self.config, {k: a.id for k, a in self.inputs.items()})
        self.out = Path(self.out) if self.out is not None else default_out(self.kind, self.id)
        self.partial = _partial_dir(self.out)
        self.metrics: dict = {}
        self.shapes: dict = {}
        self.dtypes: dict = {}
        self.extra: dict = {}

    # -- before any work -------------------------------------------------------------------
    def existing(self) -> Artifact | None:
        """The complete artifact with this id already at ``out`` (so the stage can skip).

        Raises if ``out`` holds anything else, unless ``force``.
        """
        out = self.out
        if not out.exists():
            return None
        if not out.is_dir():
            raise EscError(f"{out}: is a file; choose another --out")
        manifest = read_manifest(out)
        if manifest is not None and manifest.get("id") == self.id:
            return None if self.force else Artifact(out, manifest)
        if manifest is None and not any(out.iterdir()):
            return None
        if self.force and manifest is not None:
            return None
        what = (
            f"a {manifest.get('kind')} artifact with id {str(manifest.get('id'))[:12]}"
            if manifest
            else "files that are not an artifact"
        )
        hint = " (--force replaces it)" if manifest else ""
        raise EscError(f"{out}: already holds {what}; choose another --out{hint}")

    def begin(self) -> Path:
        """Create (or resume) the partial directory and return it."""
        self._check_writable()
        if self.partial.exists():
            mark = self._read_mark()
            if mark.get("id") != self.id or self.force:
                shutil.rmtree(self.partial)
        self.partial.mkdir(parents=True, exist_ok=True)
        (self.partial / PARTIAL_MARK).write_text(json.dumps({"id": self.id, "kind": self.kind}))
        return self.partial

    def resumable(self) -> bool:
        """Whether a partial directory of this very id is waiting (without touching it)."""
        return self.partial.exists() and self._read_mark().get("id") == self.id

    def _read_mark(self) -> dict:
        try:
            return json.loads((self.partial / PARTIAL_MARK).read_text())
        except (OSError, json.JSONDecodeError):
            return {}

    def _check_writable(self) -> None:
        parent = self.out.parent
        probe_at = parent
        while not probe_at.exists():
            probe_at = probe_at.parent
        if not probe_at.is_dir():
            raise EscError(
                f"{self.out}: {probe_at} is a file, not a directory; choose another --out"
            )
        try:
            parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryFile(dir=parent):
                pass
        except OSError as err:
            raise EscError(
                f"{self.out}: cannot write there ({err.strerror}); choose another --out"
            ) from None

    # -- at the end ------------------------------------------------------------------------
    def manifest(self) -> dict:
        return {
            "kind": self.kind,
            "schema": SCHEMAS[self.kind],
            "id": self.id,
            "esc_version": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "config": self.config,
            "runtime": self.runtime,
            "inputs": {
                k: {"path": str(a.path.resolve()), "id": a.id}
                for k, a in sorted(self.inputs.items())
            },
            "metrics": self.metrics,
            "shapes": self.shapes,
            "dtypes": self.dtypes,
            **self.extra,
        }

    def commit(self) -> Artifact:
        """Write the manifest last and rename the partial directory into place."""
        (self.partial / PARTIAL_MARK).unlink(missing_ok=True)
        manifest = self.manifest()
        manifest["bytes"] = dir_bytes(self.partial)
        tmp = self.partial / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=2, default=str) + "\n")
        os.replace(tmp, self.partial / MANIFEST)
        if self.out.exists():
            trash = self.out.parent / f".{self.out.name}.old"
            shutil.rmtree(trash, ignore_errors=True)
            os.replace(self.out, trash)
            os.replace(self.partial, self.out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(self.partial, self.out)
        return Artifact(self.out, manifest)

    def abandon(self) -> None:
        """Remove the partial directory (for failures that leave nothing worth resuming)."""
        shutil.rmtree(self.partial, ignore_errors=True)
