"""The documentation is executed: every shell and Python block of README.md and docs/*.md runs here on tiny data
the test makes, so the docs stay true as the code moves.

A block is run unless the Markdown marks it, on the line before its fence:

* ``<!-- doc-test: parse-only (why) -->``: commands are only argument-parsed by the CLI they call (a GPU, a cluster,
  a download or a long run is needed); Python is compiled and its imports executed.
* ``<!-- doc-test: skip (why) -->``: not touched (e.g. ``bash scripts/test.sh``, which *is* this suite).

Runnable blocks share one working directory, in document order (README first), with ``../shared`` pointing at the
shared data. Sizes are substituted so runs are quick (:data:`SIZES`); commands and paths are not rewritten.
:func:`test_doc_blocks_are_all_accounted_for` prints (with ``-s``) the list of blocks run, parsed and skipped.
"""

from __future__ import annotations

import ast
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL, PYTHON = ("bash", "sh", "shell", "console"), ("python", "py")
DIRECTIVE = re.compile(r"<!--\s*doc-test:\s*(run|parse-only|skip)\b\s*(.*?)-->")
# Sizes only: fewer and shorter logs, smaller pictures, a smaller vocabulary, a few training steps.
SIZES: list[tuple[str, str]] = [
    (r"(dawam-pipeline synth .*?)--logs \d+", r"\1--logs 3 --duration-s 12 --image-width 64 --image-height 32"),
    (r"'test=\*_0007\.mcap'", "'test=*_0002.mcap'"),
    (r"--vocab-sizes 256", "--vocab-sizes 64"),
    (r"^(dawam-pipeline build-bank (?!.*--vocab-sizes).*)$", r"\1 --vocab-sizes 16"),
    (r"vocab_256\.npy", "vocab_64.npy"),
    (r"(dawam train .*)", r"\1 --max-steps 2"),
]


@dataclass(frozen=True)
class Block:
    doc: Path
    line: int
    lang: str
    mode: str  # run | parse-only | skip
    why: str
    code: str

    @property
    def name(self) -> str:
        return f"{self.doc.relative_to(ROOT)}:{self.line}"


def _blocks() -> list[Block]:
    out = []
    for doc in DOCS:
        lines = doc.read_text().splitlines()
        i = 0
        while i < len(lines):
            m = re.match(r"^```(\w*)\s*$", lines[i])
            if not m:
                i += 1
                continue
            lang, start = m.group(1), i
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            if lang in SHELL + PYTHON:
                d = DIRECTIVE.search(lines[start - 1]) if start else None
                mode, why = (d.group(1), d.group(2).strip(" ()")) if d else ("run", "")
                out.append(Block(doc, start + 1, lang, mode, why, "\n".join(lines[start + 1:j])))
            i = j + 1
    return out


BLOCKS = _blocks()


def _commands(code: str) -> list[str]:
    """Shell lines joined over ``\\`` continuations, comments dropped."""
    text = re.sub(r"\\\n\s*", " ", code)
    cmds = []
    for line in text.splitlines():
        line = re.sub(r"\s+#.*$", "", line).strip()
        if line and not line.startswith("#"):
            cmds.append(line)
    return cmds


def _cli_argv(cmd: str) -> tuple[str, list[str]] | None:
    """(cli, argv) of a dawam / dawam-pipeline command (also under torchrun ``-m dawam.cli``), None otherwise."""
    words = shlex.split(cmd)
    while words and re.match(r"^[A-Z_]+=", words[0]):  # environment assignments
        words = words[1:]
    if not words:
        return None
    if words[0] in ("dawam", "dawam-pipeline"):
        return words[0], words[1:]
    if words[0] == "torchrun" and "-m" in words:
        k = words.index("-m")
        return ("dawam" if words[k + 1] == "dawam.cli" else "dawam-pipeline"), words[k + 2:]
    return None


def _parse(cli: str, argv: list[str]) -> None:
    from dawam.cli import build_parser as dawam_parser
    from pipeline.cli import build_parser as pipe_parser

    parser = dawam_parser() if cli == "dawam" else pipe_parser()
    parser.parse_args(argv)


def _check_python_imports(code: str, where: str) -> None:
    tree = ast.parse(code, where)
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            exec(compile(ast.Module([node], []), where, "exec"), {})


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("docs")
    shared = ROOT.parent / "shared"
    if shared.exists():
        (root / "shared").symlink_to(shared)
    work = root / "work"
    work.mkdir()
    return work


def _env() -> dict[str, str]:
    return os.environ | {"DAWAM_NO_PROGRESS": "1", "PYTHONPATH": str(ROOT)}


def _run_shell(cmd: str, work: Path, where: str) -> None:
    for pattern, repl in SIZES:
        cmd = re.sub(pattern, repl, cmd)
    if "<SCENE_ID>" in cmd:  # a placeholder for the reader's own scene: the first mined scene here
        import json

        man = json.loads((work / "neg" / "manifest.json").read_text())
        cmd = cmd.replace("<SCENE_ID>", man["shards"][0]["scene_ids"][0])
    words = shlex.split(cmd)
    if words[0] == "pip":
        return  # the suite's own install already did it (scripts/test.sh)
    res = subprocess.run(cmd, shell=True, cwd=work, env=_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, f"{where}: `{cmd}` exited {res.returncode}:\n{res.stderr[-3000:]}"


def _prepare(block: Block, work: Path) -> None:
    """Data a block expects that an earlier block did not make (made here, not by rewriting the block)."""
    name = block.doc.name
    if name == "mining.md" and not (work / "shards").exists():
        (work / "shards").symlink_to(work / "out" / "shards")
    if name == "labels.md" and not (work / "scene.npz").exists():
        _write_plain_scene(work / "scene.npz", work / "out" / "shards")


def _write_plain_scene(path: Path, shard_dir: Path) -> None:
    """A plain-array scene file (docs/formats.md) from the README's shards, with the vocabulary as candidates."""
    import numpy as np

    from pipeline.formats.shard import SceneDataset

    scene = SceneDataset(shard_dir)[0]
    vocab = np.load(shard_dir.parent / "bank" / "vocab_64.npy")
    np.savez(path, **scene.world.to_arrays(), candidates=vocab)


def _needs(block: Block) -> None:
    if "../shared" in block.code and not (ROOT.parent / "shared").exists():
        pytest.skip(f"{block.name} reads ../shared, which is absent")
    if "av2" in block.code and "import-av2" in block.code or "import_av2_log" in block.code:
        pytest.importorskip("pyarrow", reason="the av2 extra (pyarrow) is needed to read Argoverse 2 logs")


@pytest.mark.slow
@pytest.mark.parametrize("block", BLOCKS, ids=[b.name for b in BLOCKS])
def test_doc_block(block: Block, workdir: Path) -> None:
    if block.mode == "skip":
        assert block.why, f"{block.name}: a skipped block must say why"
        pytest.skip(f"{block.name}: {block.why}")
    if block.lang in PYTHON:
        if block.mode == "parse-only":
            _check_python_imports(block.code, block.name)
            return
        _needs(block)
        _prepare(block, workdir)
        script = workdir / f"_block_{block.doc.stem}_{block.line}.py"
        script.write_text(block.code)
        res = subprocess.run([sys.executable, str(script)], cwd=workdir, env=_env(), capture_output=True, text=True,
                             timeout=600)
        assert res.returncode == 0, f"{block.name} failed:\n{res.stderr[-3000:]}"
        return
    cmds = _commands(block.code)
    if block.mode == "parse-only":
        for cmd in cmds:
            if " ..." in cmd or cmd.endswith("..."):
                continue  # elided arguments: the full form is parsed on the line before
            cli = _cli_argv(cmd)
            if cli is not None:
                _parse(*cli)
        return
    _needs(block)
    _prepare(block, workdir)
    for cmd in cmds:
        _run_shell(cmd, workdir, block.name)


def test_doc_blocks_are_all_accounted_for() -> None:
    """Every block is run, parsed or skipped with a reason; the list shows with ``pytest -s``."""
    assert BLOCKS
    for b in BLOCKS:
        assert b.mode == "run" or b.why, f"{b.name}: '{b.mode}' needs a reason"
        print(f"{b.mode:<10} {b.name:<28} {b.lang:<7} {b.why}")
    assert sum(b.mode == "run" for b in BLOCKS) >= 5


def test_parse_only_can_fail() -> None:
    """The argument parse really checks flags: a renamed flag in a doc would fail."""
    with pytest.raises(SystemExit):
        _parse("dawam-pipeline", ["label", "shards", "--vocabulary", "v.npy", "--out", "x"])
