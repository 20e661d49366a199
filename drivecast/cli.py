"""The ``drivecast`` command line: a thin dispatcher over the project's packages.

Each verb lives in its own module, which exposes ``configure(parser)`` and ``run(args) -> int``
and keeps heavy imports (Beam, torch) inside ``run`` so that ``drivecast --help`` and light
verbs stay fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# verb -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("pipelines.synthetic.cli", "write a synthetic Waymo-format world (tars + sidecars)"),
    "inspect": ("pipelines.waymo.inspect", "print one line per frame of a tar, tfrecord or glob"),
    "sql": ("feature_store.sql_cli", "query the feature store with DuckDB (no query: interactive)"),
    "dataset": ("feature_store.dataset_cli", "build training datasets from the store by recipe"),
    "etl": ("pipelines.etl_cli", "run the Beam ETL from Waymo tars into the feature store"),
    "train": ("training.cli", "train the paper's models and baselines from a store dataset"),
    "evaluate": ("training.cli", "evaluate registered models on their dataset's test split"),
    "report": ("training.cli", "write the MAE and training-time tables and plots"),
    "models": ("training.cli", "list the model registry"),
    "serve": ("serving.cli", "serve the registry's models over HTTP (KServe-style API)"),
}


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``verb``'s module is imported and configured (the others stay unloaded)."""
    parser = argparse.ArgumentParser(
        prog="drivecast",
        description="drivecast: Waymo driving logs into a feature store and car-following models.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == verb:
            module = importlib.import_module(module_name)
            module.configure(p)
            p.set_defaults(_module=module)
    return parser


class _QuietBeamImport(logging.Filter):
    """Drops Beam's import-time notice that the optional GCP client libraries are absent."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "apitools not found" not in record.getMessage()


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(format="%(levelname)s %(name)s: %(message)s")
    for handler in logging.getLogger().handlers:
        handler.addFilter(_QuietBeamImport())
    argv = sys.argv[1:] if argv is None else list(argv)
    verb = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(verb if verb in COMMANDS else None).parse_args(argv)
    return int(args._module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
