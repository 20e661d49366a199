"""The ``drivecast`` command line: a thin dispatcher over the project's packages.

Each verb lives in its own module, which exposes ``configure(parser)`` and ``run(args) -> int``
and keeps heavy imports (Beam, torch) inside ``run`` so that ``drivecast --help`` and light
verbs stay fast. ``run`` finds the command line as typed in ``args.command_line`` (for a verb
that records what produced its outputs: simulate's summary).

Handled here once for every verb, each error as one line ``drivecast VERB: message`` on stderr
(drivecast/errors.py): a user's mistake (argparse's refusal, or a verb's ``UsageError``) exits
2; a verb's ``RunFailed``, or an error that escapes a verb, exits 1; Ctrl-C exits 130. With
``--debug`` the traceback is shown instead. A closed standard output
(``drivecast inspect ... | head -1``) ends the command quietly.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shlex
import sys

from drivecast import __version__
from drivecast.errors import FAILURE, INTERRUPTED, USAGE, CommandError, line

# verb -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("pipelines.synthetic.cli", "write a synthetic Waymo-format world (tars + sidecars)"),
    "inspect": (
        "pipelines.waymo.inspect_cli",
        "print one line per frame of a tar, tfrecord or glob",
    ),
    "sql": ("feature_store.sql_cli", "query the feature store with DuckDB (no query: interactive)"),
    "dataset": ("feature_store.dataset_cli", "build training datasets from the store by recipe"),
    "etl": ("pipelines.etl_cli", "run the Beam ETL from Waymo tars into the feature store"),
    "train": ("training.cli", "train the paper's models and baselines from a store dataset"),
    "evaluate": ("training.cli", "evaluate registered models on their dataset's test split"),
    "report": ("training.cli", "write the MAE and training-time tables and plots"),
    "models": ("training.cli", "list the model registry"),
    "retrain": ("retraining.cli", "one retraining cycle: new data, challengers, gate"),
    "schedule": ("retraining.cli", "retraining cycles on a cron and on new data"),
    "runs": ("retraining.cli", "the retraining cycles' runs table"),
    "visualize": ("serving.visualize", "write a segment's video: camera, front-car box, plots"),
    "serve": ("serving.cli", "serve the registry's models over HTTP (KServe-style API)"),
    "simulate": ("simulation.cli", "closed-loop replays: a model drives behind logged leaders"),
    "sumo": ("simulation.sumo_cli", "a model drives vehicles inside SUMO (the sumo extra)"),
    "finetune": (
        "simulation.finetune_cli",
        "closed-loop fine-tuning: a torch model trained through the replay",
    ),
}
# Verbs that neither log nor call anything that does: logging is not configured for them, so the
# ``logging`` package (~15 ms of imports) is never loaded (``inspect``'s start-up, issue 9).
UNLOGGED_VERBS = frozenset({"inspect"})
BROKEN_PIPE = 141  # 128 + SIGPIPE


class _HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, the terminal's width found as ``shutil.get_terminal_size`` finds it
    but without importing ``shutil`` (with bz2 and lzma), which argparse does for the formatter
    it makes for every argument added: a few ms of each start-up (issue 9)."""

    def __init__(self, prog: str, indent_increment: int = 2, max_help_position: int = 24):
        try:
            columns = int(os.environ.get("COLUMNS", 0))
        except ValueError:
            columns = 0
        if columns <= 0:
            try:
                columns = os.get_terminal_size(sys.__stdout__.fileno()).columns
            except (AttributeError, ValueError, OSError):
                columns = 0
        super().__init__(prog, indent_increment, max_help_position, (columns or 80) - 2)


class _Parser(argparse.ArgumentParser):
    """argparse's parser whose refusal is the one error form, one line (the usage is in
    ``--help``), exit 2; every verb's subparsers are made of this class too."""

    def error(self, message: str):
        words = self.prog.split()
        help_hint = f" (see {self.prog} --help)"
        print(line(words[1] if len(words) > 1 else None, message + help_hint), file=sys.stderr)
        sys.exit(USAGE)


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``verb``'s module is imported and configured (the others stay unloaded)."""
    parser = _Parser(
        prog="drivecast",
        description="drivecast: Waymo driving logs into a feature store and car-following models.",
        formatter_class=_HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"drivecast {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help="show the Python traceback of an error"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(
            name, help=help_text, description=help_text, formatter_class=_HelpFormatter
        )
        if name == verb:
            module = importlib.import_module(module_name)
            module.configure(p)
            p.set_defaults(_module=module)
    return parser


def _configure_logging() -> None:
    """Warnings and errors as ``LEVEL logger: message`` on stderr, without Beam's import-time
    notice that the optional GCP client libraries are absent."""
    import logging

    logging.basicConfig(format="%(levelname)s %(name)s: %(message)s")
    for handler in logging.getLogger().handlers:
        handler.addFilter(
            lambda record: "apitools not found" not in record.getMessage()  # Beam's notice
        )


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's final flush of a closed pipe is quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    verb = next((a for a in argv if not a.startswith("-")), None)
    if verb not in UNLOGGED_VERBS:
        _configure_logging()  # before the verb's module is imported: it may log on import
    debug = "--debug" in argv[: next((i for i, a in enumerate(argv) if a in COMMANDS), len(argv))]
    name = verb if verb in COMMANDS else None
    try:
        args = build_parser(verb if verb in COMMANDS else None).parse_args(argv)
        args.command_line = shlex.join(["drivecast", *argv])
        code = int(args._module.run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler, not at exit
        return code
    except BrokenPipeError:
        # The reader of our output went away (`| head -1`): nothing left to say to it. The
        # status is a shell's for a process ended by SIGPIPE, as `cat` would give.
        _silence_stdout()
        return BROKEN_PIPE
    except KeyboardInterrupt:
        if debug:
            raise
        print(line(name, "interrupted"), file=sys.stderr)
        return INTERRUPTED
    except CommandError as exc:
        if debug:
            raise
        print(line(name, exc), file=sys.stderr)
        return exc.code
    except Exception as exc:
        if debug:
            raise
        message = f"{type(exc).__name__}: {exc} (drivecast --debug ... shows the traceback)"
        print(line(name, message), file=sys.stderr)
        return FAILURE


if __name__ == "__main__":
    sys.exit(main())
