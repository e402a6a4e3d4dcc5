"""The docs check (part of ``make lint``): ``python -m tools.check_docs [ROOT]``.

Fails (exit 1, one line per fault) when
- a relative link or image in README.md or docs/ names a file that does not exist, or an
  anchor (``page.md#heading``) that is no heading of that page;
- a command in a fenced block of README.md does not exist: ``deepsim ...`` must parse with the
  real command line (``service.cli.build_parser``), ``python -m MODULE`` must name a module of the
  tree (or of the standard library), ``make TARGET`` a target of the Makefile;
- a table of figures in README.md (a body cell that is a decimal number) has no date
  (YYYY-MM-DD) and no command in backticks in the paragraph just before it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import re
import shlex
import sys
from collections.abc import Iterator
from pathlib import Path

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^\s*```")
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
COMMAND = re.compile(r"`(?:make [a-z-]+|python -m [\w.]+|deepsim [a-z]+)[^`]*`")
NUMBER = re.compile(r"^\**[-+]?\d+\.\d+\**$")
SEPARATORS = re.compile(r"\s*(?:&&|\|\||;|\||&)\s*")


def pages(root: Path) -> list[Path]:
    """README.md and every Markdown page under docs/."""
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def prose(text: str) -> Iterator[tuple[int, str]]:
    """(line number, line) of the lines outside fenced blocks, inline code blanked out."""
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield number, re.sub(r"`[^`]*`", "``", line)


def fenced_lines(text: str) -> Iterator[tuple[int, str]]:
    """(line number, line) of the lines inside fenced blocks."""
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
        elif fenced:
            yield number, line


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {slug(line.lstrip("#")) for _, line in prose(path.read_text()) if line.startswith("#")}


def check_links(root: Path) -> list[str]:
    faults = []
    for page in pages(root):
        for number, line in prose(page.read_text()):
            for target in LINK.findall(line):
                if re.match(r"^[a-z]+:", target):  # http:, https:, mailto:
                    continue
                file, _, anchor = target.partition("#")
                dest = (page.parent / file).resolve() if file else page
                where = f"{page.relative_to(root)}:{number}"
                if not dest.exists():
                    faults.append(f"{where}: link to {target}: no such file")
                elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                    faults.append(f"{where}: link to {target}: no such heading in {file or page.name}")
    return faults


def commands(text: str) -> Iterator[tuple[int, list[str]]]:
    """(line number, words) of each command of the fenced blocks: lines joined at a trailing
    backslash, comments dropped, cut at ``&&``, ``|``, ``;`` and ``&``."""
    pending: list[tuple[int, str]] = []
    for number, line in fenced_lines(text):
        pending.append((number, line.rstrip().removesuffix("\\")))
        if line.rstrip().endswith("\\"):
            continue
        start = pending[0][0]
        joined = " ".join(part for _, part in pending)
        pending = []
        try:
            words = shlex.split(joined, comments=True)
        except ValueError:
            continue
        current: list[str] = []
        for word in [*words, "&&"]:
            if SEPARATORS.fullmatch(word) or word in {"&&", "||", ";", "|", "&"}:
                if current:
                    yield start, current
                current = []
            else:
                current.append(word)


def _deepsim(words: list[str]) -> str | None:
    """The reason ``words`` (after ``deepsim``) do not parse, or None."""
    from service.cli import build_parser

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            build_parser().parse_args(words)
    except SystemExit as exc:
        if exc.code not in (0, None):
            return err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else "does not parse"
    return None


def _module_exists(root: Path, module: str) -> bool:
    """A module of the tree under ``root``, or one the running Python has (``venv``)."""
    base = root.joinpath(*module.split("."))
    if base.with_suffix(".py").is_file() or (base / "__main__.py").is_file():
        return True
    if (root / module.split(".")[0]).exists():  # a package of the tree: its module is missing
        return False
    try:
        return importlib.util.find_spec(module) is not None
    except ImportError:
        return False


def _make_targets(root: Path) -> set[str]:
    text = (root / "Makefile").read_text()
    return set(re.findall(r"^([A-Za-z][\w-]*)\s*:(?!=)", text, flags=re.M))


def check_commands(root: Path) -> list[str]:
    faults = []
    readme = root / "README.md"
    targets = _make_targets(root)
    for number, words in commands(readme.read_text()):
        where = f"README.md:{number}"
        program = Path(words[0]).name
        if program == "deepsim":
            reason = _deepsim(words[1:])
            if reason:
                faults.append(f"{where}: {' '.join(words)}: {reason}")
        elif program.startswith("python") and words[1:2] == ["-m"] and len(words) > 2:
            if not _module_exists(root, words[2]):
                faults.append(f"{where}: python -m {words[2]}: no such module in the tree")
        elif program == "make":
            for target in (w for w in words[1:] if not w.startswith("-") and "=" not in w):
                if target not in targets:
                    faults.append(f"{where}: make {target}: no such target in the Makefile")
    return faults


def check_figures(root: Path) -> list[str]:
    """Each table of figures in README.md has a date and a command in the paragraph before it."""
    faults = []
    lines = (root / "README.md").read_text().splitlines()
    outside = dict(prose("\n".join(lines)))
    i = 0
    while i < len(lines):
        if i + 1 in outside and lines[i].startswith("|"):
            start = i
            while i < len(lines) and lines[i].startswith("|"):
                i += 1
            cells = [c.strip() for row in lines[start + 2 : i] for c in row.strip("|").split("|")]
            if any(NUMBER.match(c) for c in cells):
                j = start - 1
                while j >= 0 and not lines[j].strip():
                    j -= 1
                paragraph = []
                while j >= 0 and lines[j].strip() and not lines[j].startswith(("#", "|")):
                    paragraph.append(lines[j])
                    j -= 1
                text = " ".join(reversed(paragraph))
                if not DATE.search(text) or not COMMAND.search(text):
                    faults.append(
                        f"README.md:{start + 1}: a table of figures without its date and command "
                        "in the paragraph before it"
                    )
        i += 1
    return faults


def check(root: Path) -> list[str]:
    """Every fault of the docs under ``root`` (a checkout), one line each."""
    return check_links(root) + check_commands(root) + check_figures(root)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Check README.md and docs/: links, commands, dated figures.")
    ap.add_argument("root", nargs="?", default=".", help="the checkout (default: the current folder)")
    root = Path(ap.parse_args(argv).root).resolve()
    faults = check(root)
    for fault in faults:
        print(fault, file=sys.stderr)
    print(f"docs check: {len(pages(root))} pages, {len(faults)} faults")
    return 1 if faults else 0


if __name__ == "__main__":
    sys.exit(main())
