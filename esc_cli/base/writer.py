"""Writing an artifact: :class:`ArtifactWriter` fills a hidden *partial* sibling directory
and renames it into place only when the stage finishes (:mod:`esc_cli.base.artifacts` reads
what it leaves).

``manifest.json`` is the last file written and the mark of completeness. A partial
directory remembers the id it belongs to, so a rerun of the same command can resume from it.
A writer that has begun registers itself, so a user error raised mid-stage removes its
partial directory (:func:`abandon_open_writers`). Every manifest's ``runtime`` records the
machine (:func:`esc_cli.base.machine.machine`) beside what the stage adds.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from esc_cli import __version__
from esc_cli.base import stopping, writelock
from esc_cli.base.artifacts import (
    COMMAND_ENV,
    MANIFEST,
    PARTIAL_MARK,
    SCHEMAS,
    Artifact,
    EscError,
    artifact_id,
    default_out,
    dir_bytes,
    file_list,
    partial_dir,
    read_manifest,
)
from esc_cli.base.machine import machine


def lexical_relpath(target: Path, start: Path) -> str:
    """``target`` relative to ``start`` as written, symlinks kept: an input reached through a
    link (``pretrained/paper/dataset`` -> a disk elsewhere) is found again through the same
    link in a moved or cloned tree (lineage_paths joins it the same way, without resolving)."""
    return os.path.relpath(os.path.abspath(target), os.path.abspath(start))


@dataclass
class ArtifactWriter:
    """Writes one artifact atomically.

    ``config`` is hashed into the id; ``runtime`` (workers, device, ...) is recorded in the
    manifest after this machine's CPU and torch (:func:`machine`; a stage whose work ran
    elsewhere may say so under the same keys), but does not change the id: the result
    follows the config, bit for bit on the same kind of CPU and torch.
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
        self.partial = partial_dir(self.out)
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
        """Lock, create (or resume) the partial directory and return it; refused if another
        live process is writing it (:mod:`esc_cli.base.writelock`)."""
        self._check_writable()
        try:
            writelock.acquire(self.partial)
        except writelock.LockedByAnother as held:
            pid = f" (pid {held.pid})" if held.pid else ""
            raise EscError(f"{self.out}: another esc process{pid} is writing it in "
                           f"{self.partial}; wait for it to end, or stop it and run this "
                           "command again to resume") from None
        _OPEN_WRITERS.add(self)  # only once locked: a refused writer never removes anything
        if self._read_mark().get("id") != self.id or self.force:
            for entry in self.partial.iterdir():  # all but the lock this writer holds
                if entry.is_dir():
                    shutil.rmtree(entry)
                elif entry.name != writelock.LOCK_NAME:
                    entry.unlink()
        mark = {"id": self.id, "kind": self.kind}
        try:
            command = json.loads(os.environ.get(COMMAND_ENV) or "null")
        except ValueError:
            command = None
        if isinstance(command, list):
            mark["command"] = command
        (self.partial / PARTIAL_MARK).write_text(json.dumps(mark))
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
            "runtime": {**machine(), **self.runtime},
            "inputs": {
                k: {"path": str(a.path.resolve()), "id": a.id,
                    "relpath": lexical_relpath(a.path, self.out)}
                for k, a in sorted(self.inputs.items())
            },
            "metrics": self.metrics,
            "shapes": self.shapes,
            "dtypes": self.dtypes,
            **self.extra,
        }

    def commit(self) -> Artifact:
        """Write the manifest last and rename the partial directory into place."""
        stopping.check()  # a stop whose exception was lost leaves the partial to resume
        for name in (PARTIAL_MARK, writelock.LOCK_NAME):  # held on until the rename
            (self.partial / name).unlink(missing_ok=True)
        manifest = self.manifest()
        manifest["files"] = file_list(self.partial)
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
        writelock.release(self.partial)
        _OPEN_WRITERS.discard(self)
        return Artifact(self.out, manifest)

    def abandon(self) -> None:
        """Remove the partial directory (for failures that leave nothing worth resuming)."""
        shutil.rmtree(self.partial, ignore_errors=True)
        writelock.release(self.partial)
        _OPEN_WRITERS.discard(self)

    __hash__ = object.__hash__  # writers are tracked by identity in _OPEN_WRITERS


_OPEN_WRITERS: set[ArtifactWriter] = set()


def abandon_open_writers() -> None:
    """Remove the partial directory of every writer that has begun and not committed: a
    user error stopped its stage (the CLI calls this before printing the error)."""
    for writer in list(_OPEN_WRITERS):
        writer.abandon()
