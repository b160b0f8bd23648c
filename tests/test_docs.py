"""Docs that cannot rot: every `esc ...` line in a fenced bash block of README.md and
docs/**/*.md names a subcommand that exists and only flags it accepts, every relative
link and image path points at a file that is there, each method's page shows its
dataclass's parameters as examples/method_pages.py writes them, docs/ holds prose and
figures only, and no page, study file or module speaks of how esc was made ("issue N",
"sitting", "session", the design note outside the repository). Nothing is run."""

from __future__ import annotations

import importlib.util
import re
import shlex
from pathlib import Path

import pytest
import typer

from esc_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.M | re.S)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def bash_lines(text: str) -> list[str]:
    """The logical lines (continuations joined) of the fenced bash/sh blocks."""
    lines = []
    for lang, body in FENCE.findall(text):
        if lang not in ("bash", "sh", "shell", "console"):
            continue
        body = re.sub(r"\\\n\s*", " ", body)
        lines += [line.strip().removeprefix("$ ") for line in body.splitlines()]
    return lines


def esc_invocations(line: str) -> list[list[str]]:
    """Every `esc ...` command in a shell line (after env assignments, across && ; |)."""
    line = line.split(" #", 1)[0]
    try:
        words = shlex.split(line, comments=True)
    except ValueError:
        return []
    commands, current = [], []
    for word in words:
        if word in ("&&", "||", ";", "|") or word.endswith(";"):
            if word.endswith(";") and word != ";":
                current.append(word[:-1])
            commands.append(current)
            current = []
        else:
            current.append(word)
    commands.append(current)
    found = []
    for words in commands:
        while words and re.match(r"^[A-Z_][A-Z0-9_]*=", words[0]):
            words = words[1:]
        for lead in ("time", "nohup", "command"):
            if words and words[0] == lead:
                words = words[1:]
        if words and words[0] == "esc":
            found.append(words[1:])
    return found


def is_group(command) -> bool:
    return hasattr(command, "commands")  # typer's click Group (typer vendors its own click)


def resolve(args: list[str]):
    """The click command the args name, the args after it, and its name path."""
    command = typer.main.get_command(app)
    path = ["esc"]
    while is_group(command) and args and not args[0].startswith("-"):
        sub = command.commands.get(args[0])
        if sub is None:
            raise LookupError(f"{' '.join(path)} has no subcommand {args[0]!r}")
        command, path, args = sub, [*path, args[0]], args[1:]
    return command, args, " ".join(path)


def bad_flags(command, args: list[str]) -> list[str]:
    known = {opt for p in command.params for opt in (*p.opts, *p.secondary_opts)}
    known |= {"--help"}
    flags = [a.split("=", 1)[0] for a in args if a.startswith("--")]
    return [f for f in flags if f not in known]


def all_invocations():
    for path in doc_files():
        for line in bash_lines(path.read_text()):
            for args in esc_invocations(line):
                yield path, line, args


def check_invocation(args: list[str]) -> str | None:
    """None if the invocation is valid, else what is wrong."""
    if not args or args[0].startswith("-"):
        return None  # `esc --help` and the like
    try:
        command, rest, name = resolve(args)
    except LookupError as err:
        return str(err)
    if is_group(command):
        return None  # `esc study` alone prints its help
    unknown = bad_flags(command, rest)
    return f"{name} does not accept {', '.join(unknown)}" if unknown else None


def test_every_documented_esc_command_exists_with_its_flags():
    problems = [f"{path.relative_to(ROOT)}: `{line}`: {error}"
                for path, line, args in all_invocations()
                if (error := check_invocation(args))]
    assert not problems, "\n".join(problems)


def test_the_docs_do_document_commands():
    assert sum(1 for _ in all_invocations()) > 20


@pytest.mark.parametrize("line,error", [
    ("esc finetune --task goal --method dqn --eval-epsilonn 0.05", "--eval-epsilonn"),
    ("esc finetun --task goal", "no subcommand 'finetun'"),
    ("HF_HUB_OFFLINE=1 esc eval --runs a b && esc verify --inputz x", "--inputz"),
    ("esc study run studies/x.toml --wrokers 2", "--wrokers"),
])
def test_a_misspelled_flag_or_subcommand_is_caught(line, error):
    (problem,) = [p for args in esc_invocations(line) if (p := check_invocation(args))]
    assert error in problem


def test_every_relative_link_and_image_exists():
    missing = []
    for path in doc_files():
        text = FENCE.sub("", path.read_text())  # links inside code blocks are not links
        for target in LINK.findall(text):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue
            file = target.split("#", 1)[0]
            if file and not (path.parent / file).exists():
                missing.append(f"{path.relative_to(ROOT)}: {target}")
    assert not missing, "\n".join(missing)


# -- words of the tool, not of the work that built it ------------------------------------
# "issue 22", "sitting", "session" and the design note outside the repository speak of how
# esc was made; the guide, the study files and the code speak of the tool. Matched as words,
# case-insensitive: `raysession` and `ray_session` are names, not the word.
BANNED = re.compile(r"\bissue\s*#?\d+|\bsittings?\b|\bsessions?\b|\bDESIGN\.md\b", re.I)
WORD_TREES = ("README.md", "docs", "studies", "examples", "benchmarks", "esc_cli", "tests")
WORDS_FILE = Path(__file__).resolve()  # this file spells the words out, to test the match
PYTEST_SCOPE = re.compile(r"""scope=["']session["']""")  # pytest's name for one whole run
TEXT_SUFFIXES = {".md", ".py", ".toml", ".sh", ".txt", ".cfg", ".json"}


def worded_files() -> list[Path]:
    files = []
    for tree in WORD_TREES:
        path = ROOT / tree
        found = [path] if path.is_file() else sorted(path.rglob("*"))
        files += [f for f in found if f.is_file() and f.suffix in TEXT_SUFFIXES
                  and "__pycache__" not in f.parts and f.resolve() != WORDS_FILE]
    return files


def banned_words(text: str) -> list[str]:
    return [m.group(0) for m in BANNED.finditer(PYTEST_SCOPE.sub("", text))]


def test_the_guide_and_the_code_speak_of_the_tool_not_of_its_making():
    found = [f"{path.relative_to(ROOT)}:{n}: {word!r}"
             for path in worded_files()
             for n, line in enumerate(path.read_text().splitlines(), 1)
             for word in banned_words(line)]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("line,words", [
    ("the screen of issue 22 chose it", ["issue 22"]),
    ("(Issue #23's goal)", ["Issue #23"]),
    ("fits in one sitting; two sittings", ["sitting", "sittings"]),
    ("this Session's rerun, as DESIGN.md says", ["Session", "DESIGN.md"]),
    ("base/raysession.py's ray_session joins Ray", []),
    ("an issue with the set; sessile", []),
    ('@pytest.fixture(scope="session")', []),
])
def test_the_banned_words_are_words(line, words):
    assert banned_words(line) == words


def test_the_docs_hold_prose_and_the_figures_it_shows():
    # results (runs, reports, their data) live under results/<study>/, not in the guide
    stray = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "docs").rglob("*"))
             if p.is_file() and p.suffix not in {".md", ".png", ".svg"}]
    assert not stray, "\n".join(stray)


# -- the method pages' parameters tables ------------------------------------------------
def method_pages():
    spec = importlib.util.spec_from_file_location("method_pages",
                                                  ROOT / "examples" / "method_pages.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_method_has_a_page_whose_table_is_its_dataclass():
    pages = method_pages().pages()  # refuses a page without its parameters block
    stale = [path.name for path, text in pages.items() if path.read_text() != text]
    assert not stale, f"run python examples/method_pages.py: {stale} are out of date"
    for path, text in pages.items():
        assert "## Example" in text and "esc finetune" in text and "## Results" in text, path


def test_a_method_page_table_lists_every_field_with_its_default():
    module = method_pages()
    table = module.table("dqn-embodied")
    assert "| `v_target` | `bootstrap` | `EmbodiedHyper` | (ours) what V_proj" in table
    assert "| `hidden` | `256,256` | `DQNHyper` |" in table and "| `double` | `false` |" in table
    assert "no hyperparameters" in module.table("random")
    with pytest.raises(SystemExit, match="parameters"):
        module.rewrite("a page without its block", table)


def test_the_readme_is_a_front_page():
    # SB3's front page: what esc is, the two commands, the answer, the guide's links, citing;
    # everything measured lives in docs/ and results/
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150
