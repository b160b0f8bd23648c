"""The artifact store: one directory per artifact, a manifest beside the data.

Every stage reads its inputs with :func:`open_artifact` and writes its output through an
:class:`esc_cli.base.writer.ArtifactWriter`, which fills a hidden *partial* sibling
directory and renames it into place only when the stage finishes, so an interrupted stage
never leaves anything that looks complete; ``manifest.json`` is the last file written and
the mark of completeness. This module holds what both sides share: ids, the manifest's
file list, the checks on open and the lineage walk.

Integrity: the manifest lists every data file with its size and blake2b hash (``files``),
computed when the artifact is committed. :func:`open_artifact` checks that the listed files
are there with their sizes and that the id still matches the config (cheap: no reading);
:func:`esc_cli.base.verify.verify` re-hashes them (``esc verify``).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Bump a kind's schema when the layout of what it stores changes.
SCHEMAS: dict[str, int] = {"dataset": 1, "vae": 1, "sf": 1, "fb": 1, "idm": 1, "set": 1,
                           "run": 1, "report": 1, "diagnosis": 1}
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
           "fb": "train it again", "idm": "train it again",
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


def relpath_target(artifact_path: Path, relpath: str) -> Path:
    """Where ``relpath`` leads from the artifact, joined as written (symlinks kept)."""
    return Path(os.path.normpath(Path(artifact_path).absolute() / relpath))


def lineage_paths(artifact_path: Path, ref: dict) -> list[Path]:
    """Where an input may be: its path relative to the artifact (so a moved or cloned tree
    keeps its lineage), then the absolute path recorded when it was made."""
    paths = []
    if ref.get("relpath"):
        paths.append(relpath_target(artifact_path, ref["relpath"]))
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


def article(kind: str) -> str:
    """"a" or "an" before a kind's name, as it is read aloud ("an sf", "an fb", "a set")."""
    return "an" if kind in ("sf", "fb") or kind[:1] in "aeiou" else "a"


def open_artifact(path: Path | str, kind: str | None = None) -> Artifact:
    """Open a complete artifact, checking kind, schema and completeness."""
    path = Path(path)
    want = f"{article(kind)} {kind} artifact" if kind else "an artifact"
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
        raise EscError(f"{path}: is {article(manifest['kind'])} {manifest['kind']} artifact, but "
                       f"{want} is needed here")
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

