"""minkunext: LiDAR place recognition with MinkUNeXt (benchmarks, training, maps, localization)."""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
from typing import List, Optional


def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand (:mod:`minkunext.commands`), errors in one line."""
    from . import __version__
    from .commands import COMMANDS
    from .commands.parser import OneLineParser
    ap = OneLineParser(prog="minkunext", description=__doc__)  # parse errors: one line
    ap.add_argument("--version", action="version", version=f"minkunext {__version__}")
    ap.add_argument("--debug", action="store_true",
                    help="show the traceback of an error (also MINKUNEXT_DEBUG=1)")
    ap.add_argument("--threads", type=_threads, default=None, metavar="N",
                    help="CPU threads (default: one per core, or OMP_NUM_THREADS); where other "
                         "programs keep cores busy, the cores they leave free: more threads "
                         "than free cores run several times slower (docs/performance.md)")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND",
                            help="'minkunext COMMAND --help' for its options")
    for name in COMMANDS:
        importlib.import_module(f".commands.{name}", __package__).register(sub)
    return ap


def _threads(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return n


def _reader_gone() -> int:
    """Stdout's reader closed the pipe (``minkunext models | head``): stop quietly, exit 141."""
    try:  # later writes (the interpreter's final flush) go nowhere instead of failing again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 141


def _run(args: argparse.Namespace) -> int:
    """The command's handler, its errors as one line (exit 2 for input errors, 1 for bugs)."""
    from .commands.checks import check_outputs
    from .commands.errors import error_line, is_input_error
    debug = bool(getattr(args, "debug", False)) or os.environ.get("MINKUNEXT_DEBUG") == "1"
    try:
        check_outputs(args)  # output paths before any work
        from .outputs import command_output
        with command_output(args):  # locked; finished results refused unless asked
            return int(args.func(args) or 0)
    except KeyboardInterrupt:  # atomic writes have removed their temporary files
        print(f"minkunext {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return _reader_gone()
    except Exception as e:  # noqa: BLE001 - one line on stderr; --debug shows the traceback
        if debug:
            traceback.print_exc()
        if is_input_error(e):
            print(f"minkunext {args.command}: error: "
                  f"{error_line(e, hasattr(args, 'batch_size'))}", file=sys.stderr)
            return 2
        print(f"minkunext {args.command}: internal error: {type(e).__name__}: {error_line(e)} "
              "(a bug: run with --debug or MINKUNEXT_DEBUG=1 for the traceback, please report "
              "it)", file=sys.stderr)
        return 1


def main(argv: Optional[List[str]] = None) -> int:
    """Run ``minkunext`` with ``argv`` (default: the process's arguments); the exit code."""
    try:  # Ctrl-C while the parser is built or the arguments parsed: one line, no traceback
        args = build_parser().parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)  # for results' provenance
        from .runtime import tune_cpu_allocator
        tune_cpu_allocator()
        if args.threads is not None:
            import torch
            torch.set_num_threads(args.threads)
    except KeyboardInterrupt:
        print("minkunext: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # --help / --list-keys into a closed pipe
        return _reader_gone()
    return _run(args)


if __name__ == "__main__":
    sys.exit(main())
