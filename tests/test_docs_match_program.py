"""The docs agree with the program: every `castex …` command line shown in README.md and docs/*.md names
commands, flags and presets that exist (read from the CLI's own click tree and castex/presets), so a
newcomer who copies one never meets `No such option`. Placeholders (MESH, DIR, …) are not checked."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer.main

from castex.cli import app
from castex.config import available_presets

REPO = Path(__file__).resolve().parents[1]
DOC_FILES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
ROOT = typer.main.get_command(app)


def _command_lines(text: str) -> list[str]:
    """`castex …` lines from fenced code blocks and from inline code spans."""
    lines: list[str] = []
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S):
        for raw in block.splitlines():
            line = raw.split(" #")[0].strip().removeprefix("$ ")
            for part in re.split(r"\s*(?:&&|;|\|)\s*", line):
                if part.startswith("castex "):
                    lines.append(part)
    for span in re.findall(r"`(castex [^`]+)`", text):
        words = span.split()
        # an inline span is a command line only when it names a command or a flag (`castex executable` is prose)
        if len(words) > 1 and (words[1].startswith("-") or words[1] in ROOT.commands):
            lines.append(span)
    return lines


def _options(cmd) -> set[str]:
    names = {"--help"}
    for p in cmd.params:
        names.update(o for o in getattr(p, "opts", []) if o.startswith("--"))
        names.update(o for o in getattr(p, "secondary_opts", []) if o.startswith("--"))
    return names


def _check(line: str) -> list[str]:
    """Problems with one documented command line (empty when it matches the program)."""
    try:
        tokens = shlex.split(line)
    except ValueError:
        return []  # prose with an apostrophe, not a command
    tokens = [t.strip("[]") for t in tokens[1:]]  # usage lines: `[--seed S]`
    global_opts = _options(ROOT)
    while tokens and tokens[0] in global_opts:
        tokens = tokens[1:]
    cmd, path = ROOT, ["castex"]
    while tokens and hasattr(cmd, "commands") and not tokens[0].startswith("-"):
        word = tokens[0]
        if word not in cmd.commands:
            if word.isupper() or not word.isidentifier() and word not in ("eval-prepare",):
                return []  # a placeholder like `castex COMMAND` or prose
            return [f"{' '.join(path)}: no command {word!r}"]
        cmd, path, tokens = cmd.commands[word], path + [word], tokens[1:]
    if hasattr(cmd, "commands"):
        return []
    problems, allowed = [], _options(cmd) | global_opts
    for i, tok in enumerate(tokens):
        if tok.startswith("--"):
            flag = tok.split("=", 1)[0].rstrip(",.)")
            for one in flag.split("/"):  # `--resume/--no-resume`
                if one not in allowed:
                    problems.append(f"{' '.join(path)}: no option {one}")
            if flag == "--preset" and i + 1 < len(tokens):
                value = tokens[i + 1].split("\\")[0].strip("[]|`")
                names = [v for v in re.split(r"[|,]", value) if v]
                for name in names:
                    if not name.endswith((".yaml", ".yml")) and name.isascii() and not name.isupper() \
                            and name not in available_presets() and name != "P":
                        problems.append(f"{' '.join(path)}: no preset {name!r}")
    return problems


@pytest.mark.parametrize("doc", DOC_FILES, ids=lambda p: p.name)
def test_documented_command_lines_exist(doc):
    lines = _command_lines(doc.read_text(encoding="utf-8"))
    problems = sorted({p for line in lines for p in _check(line)})
    assert not problems, "\n".join(problems)


def test_the_check_finds_a_wrong_flag_a_wrong_preset_and_a_wrong_command():
    assert _check("castex texture MESH 'a cow' -o DIR --preset smoke --texture-size 256") == []
    assert _check("castex texture MESH 'a cow' -o DIR --texture-sise 256") == ["castex texture: no option --texture-sise"]
    assert _check("castex texture MESH 'a cow' -o DIR --preset smok") == ["castex texture: no preset 'smok'"]
    assert _check("castex retexture MESH") == ["castex: no command 'retexture'"]
    assert _check("castex config show --preset paper") == []
    assert _check("castex --debug texture MESH P -o D --no-resume") == []
    assert _check("castex doctor [--preset P] [--materialz N]") == ["castex doctor: no option --materialz"]
    assert _check(r"castex texture M P -o D [--preset paper\|xl\|m+l]") == []
