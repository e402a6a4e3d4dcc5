"""The docs check (``tools.check_docs``, run by ``make lint``) passes on the tree and fails on
each fault it exists for."""

from pathlib import Path

import pytest

from tools import check_docs

ROOT = Path(__file__).resolve().parents[2]

README = """# Tool

![picture](docs/images/pic.png)

See [the pipeline](docs/pipeline.md#steps) and [the CLI](docs/cli.md).

```sh
deepsim match l.tif r.tif --out out --disp-min -4 --disp-max 4
python -m benchmarks.peers --repeats 3   # a module of the tree
make test && make lint
```

`python -m benchmarks.peers` (2026-12-25, this CPU):

| pair | seconds |
| --- | --- |
| teddy | 0.99 |
"""


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A small checkout whose docs are right: README, two pages, a picture, a Makefile, a module."""
    (tmp_path / "docs" / "images").mkdir(parents=True)
    (tmp_path / "docs" / "images" / "pic.png").write_bytes(b"\x89PNG")
    (tmp_path / "docs" / "pipeline.md").write_text("# Pipeline\n\n## Steps\n\nBack to [the README](../README.md).\n")
    (tmp_path / "docs" / "cli.md").write_text("# CLI\n\n```sh\ndeepsim match --no-such-flag\n```\n")
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "__init__.py").write_text("")
    (tmp_path / "benchmarks" / "peers.py").write_text("")
    (tmp_path / "Makefile").write_text("test: lint\n\tpytest\n\nlint:\n\truff check .\n")
    (tmp_path / "README.md").write_text(README)
    return tmp_path


def test_the_tree_passes():
    assert check_docs.check(ROOT) == []


def test_a_right_tree_passes(tree: Path):
    # only the README's commands are parsed: cli.md's synopsis may show what does not run
    assert check_docs.check(tree) == []


def _edit(tree: Path, old: str, new: str) -> None:
    text = (tree / "README.md").read_text()
    assert old in text
    (tree / "README.md").write_text(text.replace(old, new))


def test_a_broken_link_fails(tree: Path):
    _edit(tree, "(docs/cli.md)", "(docs/command-line.md)")
    assert check_docs.check(tree) == ["README.md:5: link to docs/command-line.md: no such file"]
    assert check_docs.main([str(tree)]) == 1


def test_a_missing_picture_and_anchor_fail(tree: Path):
    (tree / "docs" / "images" / "pic.png").unlink()
    _edit(tree, "#steps", "#stages")
    assert check_docs.check(tree) == [
        "README.md:3: link to docs/images/pic.png: no such file",
        "README.md:5: link to docs/pipeline.md#stages: no such heading in docs/pipeline.md",
    ]


def test_a_link_in_a_page_of_docs_is_checked_from_its_folder(tree: Path):
    (tree / "docs" / "pipeline.md").write_text("# Pipeline\n\n## Steps\n\n[the README](README.md)\n")
    assert check_docs.check(tree) == ["docs/pipeline.md:5: link to README.md: no such file"]


def test_a_link_inside_code_is_not_a_link(tree: Path):
    (tree / "docs" / "cli.md").write_text("# CLI\n\n`[x](nowhere.md)`\n\n```\n[y](nowhere.md)\n```\n")
    assert check_docs.check(tree) == []


@pytest.mark.parametrize(
    "old, new, fault",
    [
        ("--disp-max 4", "--disp-max 4 --no-such-flag", "unrecognized arguments: --no-such-flag"),
        ("deepsim match", "deepsim matches", "invalid choice: 'matches'"),
        ("match l.tif r.tif", "match l.tif", "the following arguments are required: right"),
        ("benchmarks.peers --repeats", "benchmarks.peer --repeats", "python -m benchmarks.peer: no such module"),
        ("make lint", "make docs", "make docs: no such target in the Makefile"),
    ],
)
def test_a_command_that_does_not_exist_fails(tree: Path, old: str, new: str, fault: str):
    _edit(tree, old, new)
    faults = check_docs.check(tree)
    assert len(faults) == 1 and fault in faults[0], faults


def test_a_table_of_figures_needs_its_date_and_command(tree: Path):
    _edit(tree, " (2026-12-25, this CPU)", "")
    assert check_docs.check(tree) == [
        "README.md:15: a table of figures without its date and command in the paragraph before it"
    ]
    _edit(tree, "`python -m benchmarks.peers`:", "`python -m benchmarks.peers` (2026-12-25):")
    assert check_docs.check(tree) == []
    _edit(tree, "`python -m benchmarks.peers` (2026-12-25):", "The peers (2026-12-25):")
    assert len(check_docs.check(tree)) == 1
