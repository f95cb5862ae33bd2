"""The command runner both CLIs share: user errors become one line on stderr, with documented exit codes.

Exit codes (``docs/cli.md``):

* 0: success, every input used;
* 1: the run finished but rejected some inputs (listed on stderr and in the manifest) or produced nothing;
* 2: the command could not run (bad arguments or config, unreadable or mismatched input, a file-system error);
* 130: interrupted (Ctrl-C); rerun the same command to resume.

``DAWAM_DEBUG=1`` shows the traceback instead of the one line.
"""

from __future__ import annotations

import argparse
import os
import sys

from dawam_core.config import ConfigError
from dawam_core.io import ArtifactError, DirectoryLocked

EXIT_OK, EXIT_PARTIAL, EXIT_ERROR, EXIT_INTERRUPTED = 0, 1, 2, 130


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: X)`` only where the flag itself has a default (config flags state theirs in the help)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.default is argparse.SUPPRESS or action.default is False:
            return action.help or ""
        return super()._get_help_string(action)


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a hint where it trips users: a value starting with '-' (``--lateral-offsets-m -1.5,1.5``) is
    read as another flag; written with '=' (``--lateral-offsets-m=-1.5,1.5``) it works."""

    def error(self, message: str) -> None:  # type: ignore[override]
        if "expected one argument" in message:
            message += " (a value that starts with '-' must be attached with '=', e.g. --lateral-offsets-m=-1.5,1.5)"
        super().error(message)


def _os_error_line(e: OSError) -> str:
    """``OSError`` → "what: path" without Python's ``[Errno n]`` noise."""
    what = e.strerror or type(e).__name__
    paths = [p for p in (e.filename, e.filename2) if p is not None]
    return f"{what}: {' -> '.join(map(str, paths))}" if paths else str(e)


def run_command(prog: str, args: argparse.Namespace) -> int:
    """Run a parsed subcommand (``args.func``) and map its outcome to an exit code (see the module docstring)."""
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # the reader went away (`... | head`): stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_PARTIAL
    except KeyboardInterrupt:
        print(f"{prog} {args.command}: interrupted (rerun the same command to resume)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ConfigError, ArtifactError, DirectoryLocked, ValueError, RuntimeError, OSError, MemoryError,
            KeyError, IndexError) as e:
        if os.environ.get("DAWAM_DEBUG"):
            raise
        if isinstance(e, OSError) and not isinstance(e, FileNotFoundError) or \
                isinstance(e, FileNotFoundError) and e.filename is not None:
            msg = _os_error_line(e)
        elif isinstance(e, MemoryError):
            msg = f"out of memory ({e or 'an input claims an impossible size'})"
        elif isinstance(e, KeyError):
            msg = f"missing key {e}"
        else:
            msg = str(e)
        print(f"{prog} {args.command}: error: {msg or type(e).__name__} (set DAWAM_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return EXIT_ERROR
