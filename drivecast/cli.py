"""The ``drivecast`` command line: a thin dispatcher over the project's packages.

Each verb lives in its own module, which exposes ``configure(parser)`` and ``run(args) -> int``
and keeps heavy imports (Beam, torch) inside ``run`` so that ``drivecast --help`` and light
verbs stay fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# verb -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("pipelines.synthetic.cli", "write a synthetic Waymo-format world (tars + sidecars)"),
    "inspect": ("pipelines.waymo.inspect", "print one line per frame of a tar, tfrecord or glob"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drivecast", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for verb, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(verb, help=help_text, description=help_text)
        module.configure(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args._module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
