"""Regenerate docs/cli.md from the CLIs' own --help (tests/test_cli.py checks it is current).

    python scripts/gen_cli_docs.py
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import os
import sys
from contextlib import redirect_stdout
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

INTRO = """# Command-line reference

Generated from the CLIs' own `--help` by `python scripts/gen_cli_docs.py` (a test keeps it current). Every stage
also reads a TOML file via `--config`, at the top level or in the stage's table (`[convert]`, `[label]`, `[mine]`,
...): its keys are listed under each stage (nested tables too, such as convert's `[scenes]`: in a `[convert]` file,
`[convert.scenes]` with `stride_s = 0.5`). Flags override the file and unknown keys are rejected with the list of
valid ones. Inputs, `--out` and the flags not listed as keys (e.g. synth's `--logs`, `--seed`) are command-line only.
`dawam train` takes the nested `TrainConfig` (tables `[model]`, `[loss]`, `[data]`, `[optim]`), listed at the end.

Exit codes: 0 every input was used; 1 the run finished but rejected some inputs (listed on stderr and in the
manifest) or produced nothing; 2 the command could not run (bad arguments or config, unreadable or mismatched input,
file-system error); 130 interrupted. Errors are one line; `DAWAM_DEBUG=1` shows the traceback.

The usual order: `synth` or `import-av2` (or your own layout-v1 logs) → `convert` → `build-bank` → `label` → `mine` →
`inspect` → `dawam train` → `dawam eval` / `dawam plan`; `dawam demo` chains them all.
"""


def _help(parser: argparse.ArgumentParser, argv: list[str]) -> str:
    buf = io.StringIO()
    with redirect_stdout(buf):
        try:
            parser.parse_args(argv + ["--help"])
        except SystemExit:
            pass
    return buf.getvalue()


def _config_table(cls: type, prefix: str = "") -> list[str]:
    import typing

    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows += _config_table(tp, prefix + f.name + ".")
            continue
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else "")
        text = f.metadata.get("help", "").replace("|", "\\|")
        rows.append(f"| `{prefix}{f.name}` | `{default!r}` | {text} |")
    return rows


def render() -> str:
    os.environ["COLUMNS"] = "120"
    from dawam.cli import build_parser as dawam_parser
    from dawam.config import TrainConfig
    from pipeline.cli import build_parser as pipe_parser

    out = [INTRO]
    for title, parser, prog in (("dawam-pipeline", pipe_parser(), "dawam-pipeline"),
                                ("dawam", dawam_parser(), "dawam")):
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        out.append(f"\n## `{title}`\n")
        for name, sp in sub.choices.items():
            out.append(f"\n### `{prog} {name}`\n\n```text\n{_help(parser, [name]).rstrip()}\n```\n")
            cls, table = sp._defaults.get("config_cls"), sp._defaults.get("config_table")
            if cls is not None:
                out.append(f"TOML keys (`--config`, top level or `[{table}]`):\n\n| key | default | meaning |\n"
                           "|---|---|---|")
                out += _config_table(cls)
    out.append("\n## `TrainConfig` keys (`dawam train --config`, `--set KEY=VALUE`)\n")
    out.append("| key | default | meaning |\n|---|---|---|")
    out += _config_table(TrainConfig)
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    (ROOT / "docs" / "cli.md").write_text(render())
    print("wrote docs/cli.md")
