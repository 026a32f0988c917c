"""README.md runs: every fenced ``bash`` and ``python`` block is executed, in README order, against a copy of the
shipped ``catalog.yaml`` (and the ``pipelines/`` it includes) in a scratch folder.

How to mark a block that cannot run here (a cluster, a bucket with real credentials, the 89 GB download, a
command of minutes): put this HTML comment on the line just above its opening fence (blank lines between are
fine), with the reason in the parentheses; the test reports the block as skipped with that reason::

    <!-- readme-test: skip (needs a Dask cluster) -->

A ``bash`` block that runs holds ``lyftprep …`` lines only (comments after ``#`` are dropped); each runs
in-process and must exit 0. A ``python`` block runs with ``exec``, one namespace per block. Inline commands in
prose are not run. Besides, every noise setting a block names (``--noise``, ``noise="…"``) must be declared by
the shipped catalog, skipped blocks included (the one thing about them checkable here).
"""

from __future__ import annotations

import re
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import REPO

README = REPO / "README.md"
SKIP = re.compile(r"^<!--\s*readme-test:\s*skip\s*\((?P<why>.+)\)\s*-->\s*$")
FENCE = re.compile(r"^```(?P<lang>\w*)\s*$")


@dataclass(frozen=True)
class Block:
    line: int  # of the opening fence, 1-based
    lang: str
    code: str
    skip: str | None  # the marker's reason

    @property
    def id(self) -> str:
        return f"README.md:{self.line}-{self.lang}"


def readme_blocks(text: str) -> list[Block]:
    """The fenced blocks of ``text``, each with the skip marker above it (if any)."""
    lines = text.splitlines()
    blocks, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, j = i, i + 1
        while j < len(lines) and not lines[j].startswith("```"):
            j += 1
        k = start - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        mark = SKIP.match(lines[k]) if k >= 0 else None
        blocks.append(
            Block(start + 1, m["lang"] or "text", "\n".join(lines[start + 1 : j]), mark["why"] if mark else None)
        )
        i = j + 1
    return blocks


def bash_commands(code: str) -> list[list[str]]:
    """The argv of each command line of a bash block (``#`` comments dropped)."""
    return [argv for line in code.splitlines() if (argv := shlex.split(line, comments=True))]


def noise_names(block: Block) -> set[str]:
    """Noise settings a block names: the words after ``--noise`` and the ``noise="…"`` arguments."""
    names: set[str] = set()
    if block.lang == "bash":
        for argv in bash_commands(block.code):
            for i, word in enumerate(argv):
                if word == "--noise":
                    for w in argv[i + 1 :]:
                        if w.startswith("-"):
                            break
                        names.add(w)
    names.update(re.findall(r"""\bnoise=["']([^"']+)["']""", block.code))
    return names


BLOCKS = [b for b in readme_blocks(README.read_text()) if b.lang in ("bash", "python")]


class Workspace:
    """The scratch folder the blocks share, and which blocks have run (a block runs those before it first)."""

    def __init__(self, root: Path) -> None:
        self.root, self.done = root, set()
        shutil.copyfile(REPO / "catalog.yaml", root / "catalog.yaml")
        shutil.copytree(REPO / "pipelines", root / "pipelines")

    def run(self, block: Block, capsys) -> None:
        for earlier in BLOCKS:
            if earlier.line >= block.line:
                break
            if earlier.skip is None and earlier.line not in self.done:
                self._run(earlier, capsys)
        self._run(block, capsys)

    def _run(self, block: Block, capsys) -> None:
        self.done.add(block.line)
        if block.lang == "python":
            exec(compile(block.code, block.id, "exec"), {"__name__": "readme"})
            return
        from lyftprep.cli import main

        for argv in bash_commands(block.code):
            assert argv[0] == "lyftprep", f"{block.id}: {' '.join(argv)}: only lyftprep lines run; mark the block"
            code = main(argv[1:])
            out = capsys.readouterr()
            assert code == 0, f"{block.id}: `{shlex.join(argv)}` exited {code}:\n{out.out[-3000:]}{out.err[-3000:]}"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Workspace:
    return Workspace(tmp_path_factory.mktemp("readme"))


@pytest.mark.slow  # ~50 CPU-s in all: synth 16 scenes, the embedded sample's build, verify with hashes, render
@pytest.mark.parametrize("block", BLOCKS, ids=[b.id for b in BLOCKS])
def test_readme_block_runs(block: Block, workspace: Workspace, capsys, monkeypatch):
    if block.skip is not None:
        pytest.skip(f"{block.id}: {block.skip}")
    monkeypatch.chdir(workspace.root)
    workspace.run(block, capsys)


def test_every_noise_setting_the_readme_names_is_declared():
    from lyftprep.pipeline.config import load_catalog

    declared = set(load_catalog(REPO / "catalog.yaml").noise_names)
    used = {(b.id, n) for b in BLOCKS for n in noise_names(b)}
    assert used, "the README names no noise setting: the parser is broken"
    missing = sorted(f"{where}: {name}" for where, name in used if name not in declared)
    assert not missing, "declare these in catalog.yaml or fix the README:\n" + "\n".join(missing)


def test_the_marker_and_the_parser():
    text = (
        "a\n\n<!-- readme-test: skip (needs a cluster) -->\n\n```bash\nlyftprep build --noise a b --dry-run  # x\n```\n"
        '```python\ncat.query("x", noise="c")\n```\n'
    )
    bash, py = readme_blocks(text)
    assert (bash.line, bash.lang, bash.skip) == (5, "bash", "needs a cluster") and py.skip is None
    assert bash_commands(bash.code) == [["lyftprep", "build", "--noise", "a", "b", "--dry-run"]]
    assert noise_names(bash) == {"a", "b"} and noise_names(py) == {"c"}
    assert any(b.skip for b in BLOCKS) and any(b.skip is None for b in BLOCKS)
