"""`esc ls`: every artifact under a directory, as a table or as its lineage tree.

An artifact is a directory holding ``manifest.json`` (nothing below it is searched); an
unfinished stage is a hidden ``.<name>.partial`` directory, listed as incomplete with the
command that resumes it; a manifest that cannot be read, or whose cheap integrity checks
fail (its id no longer matches, a listed file is missing or of another size), is listed as
damaged rather than stopping the listing.

The tree follows the manifests' ``inputs``: each artifact sits under its deepest input
present in the listing (an sf under its vae rather than its dataset, a report under the
longest of its runs' chains); an input that is not already above it on that chain gets a
one-line reference ("↳ report … (shown under …)"), so every edge of the lineage shows and
every artifact's full entry appears once.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from rich.markup import escape
from rich.table import Table
from rich.tree import Tree

from esc_cli.base.artifacts import MANIFEST, PARTIAL_MARK, SCHEMAS, EscError, intact_problem

PARTIAL = re.compile(r"\.(?P<name>.+)\.partial")
STATUS_STYLE = {"complete": "", "incomplete": "yellow", "damaged": "red"}
# stages whose same command goes on from a checkpoint only when told to
NEEDS_RESUME_FLAG = ("train-vae", "train-sf", "train-fb", "train-idm", "finetune")
STAGE_OF = {"dataset": "collect", "vae": "train-vae", "sf": "train-sf", "fb": "train-fb",
            "idm": "train-idm",
            "set": "build-set",
            "run": "finetune", "report": "eval", "diagnosis": "diagnose"}


@dataclass
class Entry:
    """One row of the listing."""

    path: Path  # the artifact's directory (for an unfinished stage: where it will land)
    status: str  # complete | incomplete | damaged
    kind: str | None = None
    id: str | None = None
    created: str | None = None
    config: str = ""  # the main config in a few words
    metric: str = ""  # the headline metric, or what is wrong
    inputs: dict[str, str] = field(default_factory=dict)  # input name -> id
    resume: str | None = None  # the command that resumes an unfinished stage

    @property
    def short_id(self) -> str:
        return self.id[:12] if self.id else "-"

    def as_json(self, root: Path, parent: str | None = None) -> dict:
        return {"kind": self.kind, "id": self.id, "short_id": self.short_id,
                "path": shown_path(self.path, root), "status": self.status,
                "created": self.created, "config": self.config, "metric": self.metric,
                "inputs": self.inputs, "parent": parent, "resume": self.resume}


def shown_path(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix() or "."
    except ValueError:
        return str(path)


# -- finding ---------------------------------------------------------------------------------
def find(root: Path) -> list[Entry]:
    """Every artifact and unfinished stage under ``root``, sorted by path."""
    root = Path(root)
    if not root.exists():
        raise EscError(f"{root}: no such directory; pass a directory of artifacts (the "
                       "default is artifacts/)")
    if not root.is_dir():
        raise EscError(f"{root}: is a file, not a directory of artifacts")
    entries = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        if MANIFEST in filenames:
            entries.append(read_entry(here))
            dirnames[:] = []  # an artifact holds no other artifacts
            continue
        for name in dirnames:
            if (match := PARTIAL.fullmatch(name)) is not None:
                entries.append(partial_entry(here / name, here / match["name"]))
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
    return sorted(entries, key=lambda e: (str(e.path), e.status))


def read_entry(path: Path) -> Entry:
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError) as err:
        return Entry(path, "damaged", metric=f"damaged: manifest.json is not valid JSON ({err})")
    if not isinstance(manifest, dict) or not {"kind", "id", "config"} <= set(manifest):
        return Entry(path, "damaged", metric="damaged: manifest.json lacks kind, id or config")
    entry = Entry(path, "complete", kind=str(manifest["kind"]), id=str(manifest["id"]),
                  created=_created(manifest.get("created")),
                  inputs={name: ref.get("id") for name, ref in _inputs(manifest).items()})
    entry.config = _words(CONFIG_WORDS, manifest)
    entry.metric = _words(METRIC_WORDS, manifest)
    try:
        problem = intact_problem(path, manifest)
    except (KeyError, TypeError, ValueError, OSError) as err:
        problem = f"manifest.json is not one esc wrote ({err})"
    if problem is not None:
        entry.status, entry.metric = "damaged", f"damaged: {problem} (esc verify {path})"
    return entry


def partial_entry(partial: Path, out: Path) -> Entry:
    try:
        mark = json.loads((partial / PARTIAL_MARK).read_text())
    except (OSError, ValueError):
        mark = {}
    stamp = partial / PARTIAL_MARK if (partial / PARTIAL_MARK).exists() else partial
    created = datetime.fromtimestamp(stamp.stat().st_mtime).strftime("%Y-%m-%d %H:%M")
    kind = mark.get("kind")
    resume = resume_command(kind, mark.get("command"), out)
    return Entry(out, "incomplete", kind=kind, id=mark.get("id"), created=created,
                 config=f"incomplete (resume with {resume})", resume=resume)


def resume_command(kind: str | None, command: list | None, out: Path) -> str:
    """The command that goes on with an unfinished stage: the one recorded in its partial
    directory (with --resume where the stage needs it), else what to rerun."""
    if isinstance(command, list) and command:
        words = [str(w) for w in command]
        stage = words[1] if len(words) > 1 else ""
        if stage in NEEDS_RESUME_FLAG and "--resume" not in words:
            words.append("--resume")
        return " ".join(words)
    stage = STAGE_OF.get(kind or "")
    if stage is None:
        return "the command that started it"
    flag = " --resume" if stage in NEEDS_RESUME_FLAG else ""
    return f"the same esc {stage} command{flag} --out {out}"


def _created(value) -> str | None:
    """A manifest's ``created`` (UTC, ISO) in local time, to the minute."""
    try:
        return datetime.fromisoformat(str(value)).astimezone().strftime("%Y-%m-%d %H:%M")
    except ValueError:
        return None


def _inputs(manifest: dict) -> dict:
    inputs = manifest.get("inputs")
    return {k: v for k, v in inputs.items() if isinstance(v, dict)} if isinstance(
        inputs, dict) else {}


# -- a few words per kind ----------------------------------------------------------------------
def count(n) -> str:
    """1000000 -> 1M, 150000 -> 150k, 2500 -> 2.5k, 1234 -> 1,234."""
    n = int(n)
    for size, suffix in ((1_000_000, "M"), (1_000, "k")):
        if n >= size and n % (size // 10) == 0:
            return f"{n / size:g}{suffix}"
    return f"{n:,}"


def _dataset_config(c: dict, m: dict) -> str:
    if c.get("source") == "minari":
        domains = f", {c['domains']} domains" if c["domains"] > 1 else ""
        return f"minari {c['minari_id']}, {c['episodes']} episodes{domains}"
    return f"{c['domains']} × {count(c['samples_per_domain'])}, seed {c['seed']}"


def _report_metric(c: dict, m: dict) -> str:
    """The report's methods by final success, best first (at most three)."""
    final = {k.removesuffix(".final_success"): v for k, v in m.items()
             if k.endswith(".final_success")}
    best = sorted(final, key=final.get, reverse=True)[:3]
    return ("final success: " + ", ".join(f"{name} {final[name]:.2f}" for name in best)
            if best else "")


CONFIG_WORDS = {
    "dataset": _dataset_config,
    "vae": lambda c, m: f"d={c['latent_dim']}, {count(c['steps'])} steps",
    "fb": lambda c, m: (f"d={c['z_dim']}, {c['conservative']}, {count(c['steps'])} steps"),
    "idm": lambda c, m: f"d={c['dim']}, {count(c['steps'])} steps",
    "sf": lambda c, m: (f"λu={c['lambda_u']:g} λl={c['lambda_l']:g}, "
                        f"{count(c['steps'])} steps"),
    "set": lambda c, m: f"K={c['k']}",
    "run": lambda c, m: f"{c['method']} · {c['task']} · {c['seeds']} seeds × {count(c['steps'])}",
    "report": lambda c, m: f"{m['methods']} methods · {m['task']}",
    "diagnosis": lambda c, m: f"{c['task']} · {count(c['replay_episodes'])} replay episodes",
}
METRIC_WORDS = {
    "dataset": lambda c, m: f"{count(m['samples'])} samples",
    "vae": lambda c, m: f"elbo {m['elbo']:.2f}",
    "fb": lambda c, m: f"fb loss {m['train_fb_last']:.3f}" if "train_fb_last" in m else "",
    "idm": lambda c, m: (f"action accuracy {m['train_accuracy_last']:.2f} "
                         f"(chance {m['chance']:.2f})"),
    "sf": lambda c, m: (f"probe {m['domain_probe_accuracy']:.2f} "
                        f"(chance {m['chance']:.2f})"),
    "set": lambda c, m: f"inertia/sample {m['inertia_per_sample']:.3g}",
    "run": lambda c, m: f"final success {m['final_success_mean']:.2f}",
    "report": _report_metric,
    "diagnosis": lambda c, m: (f"offline success {m['offline_success_embodied']:.2f} "
                               f"(random groups {m['offline_success_random_groups']:.2f})"),
}


def _words(table: dict, manifest: dict) -> str:
    """The kind's few words, or '' where the manifest lacks what they need."""
    words = table.get(manifest.get("kind"))
    if words is None:
        return ""
    config, metrics = manifest.get("config"), manifest.get("metrics")
    try:
        return words(config if isinstance(config, dict) else {},
                     metrics if isinstance(metrics, dict) else {})
    except (KeyError, TypeError, ValueError, AttributeError):
        return ""


# -- showing ---------------------------------------------------------------------------------
COLUMNS = ("kind", "id", "path", "created", "config", "metric")


def table(entries: list[Entry], root: Path) -> Table:
    out = Table(title=f"{len(entries)} artifacts under {root}")
    for column in COLUMNS:  # short columns stay on one line; the long ones fold
        out.add_column(column, overflow="fold", no_wrap=column in ("kind", "id", "created"))
    for e in entries:
        style = STATUS_STYLE[e.status]
        out.add_row(*(escape(v) for v in (e.kind or "?", e.short_id, shown_path(e.path, root),
                                          e.created or "", e.config, e.metric)),
                    style=style or None)
    return out


def label(e: Entry, root: Path) -> str:
    words = "  ".join(w for w in (e.config, e.metric) if w)
    text = f"[bold]{escape(e.kind or '?')}[/bold] {e.short_id}  {escape(shown_path(e.path, root))}"
    style = STATUS_STYLE[e.status]
    words = escape(words)
    return f"{text}  [{style}]{words}[/{style}]" if style else f"{text}  {words}"


def parents(entries: list[Entry]) -> dict[int, int | None]:
    """Each entry's primary parent (index): its input of the longest chain in the listing."""
    by_id = {e.id: i for i, e in enumerate(entries) if e.id and e.status != "incomplete"}
    depth: dict[int, int] = {}

    def depth_of(i: int, seen: frozenset = frozenset()) -> int:
        if i not in depth:
            ups = [by_id[v] for v in entries[i].inputs.values() if v in by_id and by_id[v]
                   not in seen and by_id[v] != i]
            depth[i] = 1 + max((depth_of(u, seen | {i}) for u in ups), default=-1)
        return depth[i]

    chosen: dict[int, int | None] = {}
    for i, e in enumerate(entries):
        ups = sorted({by_id[v] for v in e.inputs.values() if v in by_id and by_id[v] != i})
        chosen[i] = max(ups, key=lambda u: (depth_of(u), -u)) if ups else None
    return chosen


def ancestors(primary: dict[int, int | None], i: int) -> set[int]:
    """The entries above ``i`` along its primary parents."""
    found: set[int] = set()
    up = primary[i]
    while up is not None and up not in found and up != i:
        found.add(up)
        up = primary[up]
    return found


def tree(entries: list[Entry], root: Path, kind: str | None = None) -> Tree:
    """The lineage as a Rich tree; with ``kind``, the subtrees of that kind's artifacts."""
    primary = parents(entries)
    by_id = {e.id: i for i, e in enumerate(entries) if e.id and e.status != "incomplete"}
    children: dict[int | None, list[int]] = {}
    refs: dict[int, list[int]] = {}  # input -> entries it is a secondary input of
    for i, e in enumerate(entries):
        children.setdefault(primary[i], []).append(i)
        above = ancestors(primary, i)
        for up in sorted({by_id[v] for v in e.inputs.values() if v in by_id} - above - {i}):
            refs.setdefault(up, []).append(i)  # an edge the primary chain does not show
    top = Tree(f"artifacts under {escape(str(root))}", guide_style="dim")

    def add(node: Tree, i: int, seen: set) -> None:
        branch = node.add(label(entries[i], root))
        seen.add(i)
        for j in children.get(i, []):
            if j not in seen:
                add(branch, j, seen)
        for j in refs.get(i, []):
            e, under = entries[j], primary[j]
            where = shown_path(entries[under].path, root) if under is not None else "?"
            branch.add(f"[dim]↳ {escape(e.kind or '?')} {e.short_id}  "
                       f"{escape(shown_path(e.path, root))} (shown under {escape(where)})[/dim]")

    starts = ([i for i, e in enumerate(entries) if e.kind == kind] if kind
              else children.get(None, []))
    seen: set = set()
    for i in starts:
        add(top, i, seen)
    for i in range(len(entries)):  # a cycle of inputs (hand-edited manifests): still shown
        if i not in seen and not kind:
            add(top, i, seen)
    return top


def check_kind(kind: str | None) -> None:
    if kind is not None and kind not in SCHEMAS:
        raise EscError(f"--kind {kind}: unknown; kinds are {', '.join(SCHEMAS)}")


def rows(entries: list[Entry], root: Path, kind: str | None = None) -> list[dict]:
    """``--json``: one dict per entry (of ``kind`` if given), with its primary parent's id."""
    primary = parents(entries)
    return [e.as_json(root, entries[primary[i]].id if primary[i] is not None else None)
            for i, e in enumerate(entries) if kind is None or e.kind == kind]
