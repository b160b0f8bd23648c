"""Docs that cannot rot: every `esc ...` line in a fenced bash block of README.md and
docs/**/*.md names a subcommand that exists and only flags it accepts, and every relative
link and image path points at a file that is there. Nothing is run."""

from __future__ import annotations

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
