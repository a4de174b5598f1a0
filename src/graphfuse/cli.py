"""The `graphfuse` command line. Each command lives in its own module under graphfuse.commands with
`add_parser(subparsers)` and `run(args) -> int`; this file only dispatches and turns errors into one line."""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from graphfuse.errors import GraphfuseError

# Command modules, in the order `graphfuse --help` lists them.
COMMANDS = [
    "graphfuse.commands.simulate",
    "graphfuse.commands.info",
    "graphfuse.commands.estimate",
    "graphfuse.commands.compare",
    "graphfuse.commands.evaluate",
    "graphfuse.commands.fault",
    "graphfuse.commands.repair",
    "graphfuse.commands.check",
    "graphfuse.commands.run",
    "graphfuse.commands.report",
]


def one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


class Terminated(BaseException):
    """SIGTERM or SIGHUP: unwinds like Ctrl-C, so a study stops its workers and leaves no partial output."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="graphfuse", description="Simulate, check, fault, estimate and evaluate ground-rover state estimators (GTSAM smoother, robot_localization-style EKF, AMCL).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, _raise_terminated)
    try:
        return int(args.func(args) or 0)
    except Terminated as e:
        name = signal.Signals(e.signum).name
        print(f"graphfuse {args.command}: stopped by {name}; finished outputs were kept, nothing half-written",
              file=sys.stderr)
        return 128 + e.signum
    except GraphfuseError as e:
        print(f"graphfuse {args.command}: error: {one_line(e)}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"graphfuse {args.command}: interrupted; finished outputs were kept, nothing half-written", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`graphfuse info x | head`): nothing more to say, and no traceback at exit
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except (OSError, MemoryError) as e:
        print(f"graphfuse {args.command}: error: {one_line(e)}", file=sys.stderr)
        return 2
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
