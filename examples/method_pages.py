"""Write each method page's parameters table (docs/methods/<name>.md) from the method's
hyperparameter dataclass, so the page cannot drift from the code.

    python examples/method_pages.py          # rewrite the tables in place
    python examples/method_pages.py --check  # exit 1 if a page's table is out of date

Only the block between ``<!-- parameters -->`` and ``<!-- /parameters -->`` is rewritten;
the rest of each page is prose. A field's description is its ``help`` metadata if it has
one, else the comment on its line in the dataclass (or the comment lines right above it,
when the line has none or only a symbol); the standard DQN names that carry no comment are
described by GLOSSARY below. tests/test_docs.py checks the committed pages equal what this writes.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import io
import sys
import textwrap
import tokenize
from dataclasses import MISSING, fields
from pathlib import Path

from esc_cli.methods.registry import METHODS, VARIANT_FIELDS  # name -> method; .Hyper

PAGES = Path(__file__).resolve().parents[1] / "docs" / "methods"
START, END = "<!-- parameters -->", "<!-- /parameters -->"
GLOSSARY = {  # CleanRL's dqn.py names, for fields whose declaration has no comment
    "hidden": "Q's hidden layer widths (an MLP), e.g. `hidden=128,128`",
    "learning_rate": "Adam's step size for Q",
    "gamma": "discount factor",
    "buffer_size": "replay capacity, in transitions per seed",
    "batch_size": "transitions per update, per seed",
    "start_e": "ε at step 0",
    "end_e": "ε after the decay",
    "learning_starts": "env steps before the first update",
    "v_hidden": "V_proj's hidden layer widths (an MLP)",
    "v_learning_rate": "Adam's step size for V_proj",
}


def comments(cls: type) -> dict[str, str]:
    """field name -> the comment beside its declaration in ``cls``'s own source."""
    source = textwrap.dedent(inspect.getsource(cls))
    lines = source.splitlines()
    notes = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            notes[tok.start[0]] = tok.string.lstrip("#").strip()
    found, used = {}, set()  # used: comment lines read as a field's continuation
    for node in ast.parse(source).body[0].body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        row = node.lineno
        above, r = [], row - 1  # the comment block right above the line
        while r in notes and r not in used and lines[r - 1].lstrip().startswith("#"):
            above.insert(0, notes[r])
            r -= 1
        text = notes.get(row)
        if text is None:
            text = " ".join(above)
        elif text.endswith((";", ",")) and row + 1 in notes:  # continued on the next line
            text = f"{text} {notes[row + 1]}"
            used.add(row + 1)
        elif len(text.split()) < 3 and above:  # a bare symbol: the block above says what
            text = f"{text}: {' '.join(above)}"
        found[node.target.id] = text
    return found


def described(hyper: type) -> dict[str, tuple[str, str]]:
    """field name -> (the class that declares it, its description)."""
    out = {}
    for cls in reversed(hyper.__mro__):
        if "__dataclass_fields__" not in vars(cls):
            continue
        for name, text in comments(cls).items():
            out[name] = (cls.__name__, text)
    return out


def shown(value) -> str:
    """A default as ``--hp NAME=VALUE`` takes it."""
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def table(name: str) -> str:
    hyper = METHODS[name].Hyper
    rows = fields(hyper)
    if not rows:
        return (f"`{name}` has no hyperparameters (`{hyper.__name__}` is empty): it trains "
                "nothing, so `--hp` is refused.\n")
    notes = described(hyper)
    out = [f"Made from `{hyper.__module__}.{hyper.__name__}`; set any with "
           "`--hp NAME=VALUE`.", "", "| `--hp` field | default | declared in | what it is |",
           "|---|---|---|---|"]
    for f in rows:
        default = f.default if f.default is not MISSING else f.default_factory()
        where, text = notes.get(f.name, (hyper.__name__, ""))
        text = f.metadata.get("help") or text or GLOSSARY.get(f.name, "")
        if f.name in VARIANT_FIELDS:
            text = f"(ours) {text}"
        text = text.replace("|", "\\|") or "–"
        out.append(f"| `{f.name}` | `{shown(default)}` | `{where}` | {text} |")
    return "\n".join(out) + "\n"


def rewrite(text: str, block: str) -> str:
    """``text`` with its parameters block replaced by ``block``."""
    head, start, rest = text.partition(START)
    _, end, tail = rest.partition(END)
    if not (start and end):
        raise SystemExit(f"no {START} ... {END} block")
    return f"{head}{START}\n{block}{END}{tail}"


def pages() -> dict[Path, str]:
    """Each method page, as this script writes it."""
    return {PAGES / f"{name}.md": rewrite((PAGES / f"{name}.md").read_text(), table(name))
            for name in METHODS}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if stale")
    args = parser.parse_args()
    stale = [path for path, text in pages().items() if path.read_text() != text]
    if args.check:
        for path in stale:
            print(f"{path.name}: its parameters table is out of date; run {sys.argv[0]}")
        return 1 if stale else 0
    for path, text in pages().items():
        path.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
