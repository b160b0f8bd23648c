"""The artifact store: one directory per artifact, a manifest beside the data.

Every stage reads its inputs with :func:`open_artifact` and writes its output through an
:class:`ArtifactWriter`. The writer fills a hidden *partial* sibling directory and renames
it into place only when the stage finishes, so an interrupted stage never leaves anything
that looks complete; ``manifest.json`` is the last file written and the mark of
completeness. A partial directory remembers the id it belongs to, so a rerun of the same
command can resume from it (collect's finished domains, a trainer's checkpoint).

Integrity: the manifest lists every data file with its size and blake2b hash (``files``),
computed when the artifact is committed. :func:`open_artifact` checks that the listed files
are there with their sizes and that the id still matches the config (cheap: no reading);
:func:`esc_cli.base.verify.verify` re-hashes them (``esc verify``). A writer that has
begun registers itself, so a user error raised mid-stage (a damaged input found while
reading) removes its partial directory: nothing half-written stays behind
(:func:`abandon_open_writers`).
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
from esc_cli.base import writelock

# Bump a kind's schema when the layout of what it stores changes.
SCHEMAS: dict[str, int] = {"dataset": 1, "vae": 1, "sf": 1, "set": 1, "run": 1, "report": 1,
                           "diagnosis": 1}
MANIFEST = "manifest.json"
PARTIAL_MARK = "partial.json"
HASH = "blake2b"  # the files' hash: hashlib.blake2b, 32-byte digest, hex
HASH_BLOCK = 1 << 20
DEFAULT_ROOT = Path("artifacts")
# the command line of the ``esc`` process, as JSON (set by the CLI's entry point, inherited
# by its workers): a partial directory records it, so ``esc ls`` can say how to resume
COMMAND_ENV = "ESC_COMMAND"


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


def file_hash(path: Path) -> str:
    digest = hashlib.blake2b(digest_size=32)
    with path.open("rb") as file:
        while block := file.read(HASH_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def data_files(root: Path) -> list[str]:
    """The artifact's data files: every file below ``root`` but its manifest, relative,
    sorted (the order of ``files``)."""
    return sorted(f.relative_to(root).as_posix() for f in root.rglob("*")
                  if f.is_file() and f.name not in (MANIFEST, MANIFEST + ".tmp", PARTIAL_MARK))


def file_list(root: Path) -> dict[str, dict]:
    """``files`` of a manifest: relative path -> {bytes, blake2b}."""
    return {name: {"bytes": (root / name).stat().st_size, HASH: file_hash(root / name)}
            for name in data_files(root)}


def damaged(path: Path, what: str, rebuild: str = "build it again") -> EscError:
    """The one line for a damaged artifact, naming what is wrong and how to go on."""
    return EscError(f"{path}: is damaged: {what}; run `esc verify {path}` to see every "
                    f"damaged file, and {rebuild}")


REBUILD = {"dataset": "collect it again", "vae": "train it again", "sf": "train it again",
           "set": "build it again", "run": "run finetune again", "report": "run eval again",
           "diagnosis": "run diagnose again"}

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

    def check_hash(self, name: str) -> None:
        """For a small file a stage reads whole anyway (weights, prototypes, curves): its hash
        against the manifest's, so a flipped byte is refused, not used. Nothing to check in
        a manifest from before ``files``."""
        entry = listed_files(self.manifest).get(name)
        if entry is not None and file_hash(self.path / name) != entry[HASH]:
            raise damaged(self.path, f"{name} does not match its hash",
                          REBUILD.get(self.kind, "build it again"))

    def input_artifact(self, kind: str) -> Artifact:
        """Open the input of ``kind`` this artifact was made from (lineage walk): where its
        recorded relative path leads from this artifact, else its recorded absolute path;
        the one whose id matches."""
        if kind not in self.inputs:
            raise EscError(f"{self.path}: this {self.kind} artifact has no '{kind}' input")
        ref = self.inputs[kind]
        candidates = input_paths(self.path, ref)
        if not candidates:
            where = " or ".join(str(p) for p in lineage_paths(self.path, ref))
            how = (f"put it back, or rebuild {self.path.name}" if kind != "dataset" else
                   "put it back there, or collect it again: collect is deterministic, so the "
                   "same esc collect command brings the same id back (pretrained/README.md "
                   "names the commands of the shipped pieces)")
            raise EscError(f"{self.path}: its {kind} input ({ref['id'][:12]}) is not at {where}; "
                           f"{how}")
        found = None
        for path in candidates:
            found = open_artifact(path, kind=kind)
            if found.id == ref["id"]:
                return found
        raise EscError(
            f"{candidates[-1]}: holds {kind} {found.id[:12]}, but {self.path} was made from "
            f"{ref['id'][:12]}; point it at the artifact it was built from"
        )


def lineage_paths(artifact_path: Path, ref: dict) -> list[Path]:
    """Where an input may be: its path relative to the artifact (so a moved or cloned tree
    keeps its lineage), then the absolute path recorded when it was made."""
    paths = []
    if ref.get("relpath"):
        paths.append(Path(os.path.normpath(Path(artifact_path).absolute() / ref["relpath"])))
    if ref.get("path"):  # shipped pieces (pretrained/) record no machine's absolute path
        paths.append(Path(ref["path"]))
    return list(dict.fromkeys(paths))


def input_paths(artifact_path: Path, ref: dict) -> list[Path]:
    """The places of :func:`lineage_paths` that exist."""
    return [p for p in lineage_paths(artifact_path, ref) if p.exists()]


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
        partial = "an unfinished stage (rerun it to finish)" if partial_dir(path).exists() else (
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
    check_intact(path, manifest)
    return Artifact(path, manifest)


def expected_id(manifest: dict) -> str:
    inputs = {k: ref.get("id") for k, ref in manifest.get("inputs", {}).items()}
    return artifact_id(manifest["kind"], manifest["config"], inputs)


def listed_files(manifest: dict) -> dict:
    """The manifest's ``files`` (path -> {bytes, blake2b}); empty for a manifest written
    before files were listed (early reports held a plain list of names there)."""
    files = manifest.get("files")
    return files if isinstance(files, dict) else {}


def intact_problem(path: Path, manifest: dict) -> str | None:
    """What the cheap checks on open find wrong, in a few words, or None: the id still
    matches the config, and every listed file is there with its size."""
    if expected_id(manifest) != manifest["id"]:
        return "manifest.json was edited: its id no longer matches its config and inputs"
    for name, entry in listed_files(manifest).items():
        file = path / name
        if not file.is_file():
            return f"{name} is missing"
        size = file.stat().st_size
        if size != entry["bytes"]:
            return f"{name} has {size:,} bytes, its manifest says {entry['bytes']:,}"
    return None


def check_intact(path: Path, manifest: dict) -> None:
    """The cheap checks on open (:func:`intact_problem`) as one line. Manifests from before
    ``files`` existed pass on the id alone."""
    problem = intact_problem(path, manifest)
    if problem is not None:
        raise damaged(path, problem, REBUILD.get(manifest["kind"], "build it again"))


def partial_dir(out: Path) -> Path:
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
            "runtime": self.runtime,
            "inputs": {
                k: {"path": str(a.path.resolve()), "id": a.id,
                    "relpath": os.path.relpath(a.path.resolve(), self.out.resolve())}
                for k, a in sorted(self.inputs.items())
            },
            "metrics": self.metrics,
            "shapes": self.shapes,
            "dtypes": self.dtypes,
            **self.extra,
        }

    def commit(self) -> Artifact:
        """Write the manifest last and rename the partial directory into place."""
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
