"""``drivecast dataset``: build training datasets from the store by recipe, list them.

    drivecast dataset build [--store DIR] [--recipe corrected|paper] [--past 10] [--future 5]
                            [--stride S] [--out DIR] [--force]
    drivecast dataset list  [--store DIR] [--out DIR]

``build`` prints the dataset id, its folder and the windows per split (``reused`` when the
same recipe over the same store files was built before and the build was skipped). ``list``
prints one line per dataset: id, recipe, windows per split, creation time.
"""

from __future__ import annotations

import argparse
import sys
from typing import TextIO

from feature_store import fsio
from feature_store.recipes import DATASET_SPLITS, DEFAULT_RECIPE, RECIPES
from feature_store.schema import FRAMES

DEFAULT_STORE = "data/store"  # the ETL config's default store


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's sub-commands and arguments."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    build = sub.add_parser("build", help="build (or find) a dataset of a recipe")
    build.add_argument("--store", default=DEFAULT_STORE, help="store root (default: %(default)s)")
    build.add_argument(
        "--recipe", choices=sorted(RECIPES), default=DEFAULT_RECIPE, help="default: %(default)s"
    )
    build.add_argument("--past", type=int, help="observed frames per window (recipe: 10)")
    build.add_argument("--future", type=int, help="predicted frames per window (recipe: 5)")
    build.add_argument("--stride", type=int, help="frames between window starts (recipe: 1)")
    build.add_argument("--out", help="folder of dataset folders (default: STORE/datasets)")
    build.add_argument("--force", action="store_true", help="rebuild even if already built")
    ls = sub.add_parser("list", help="list the built datasets")
    ls.add_argument("--store", default=DEFAULT_STORE, help="store root (default: %(default)s)")
    ls.add_argument("--out", help="folder of dataset folders (default: STORE/datasets)")


def _counts(counts: dict[str, int]) -> str:
    return " ".join(f"{s}={counts.get(s, 0)}" for s in DATASET_SPLITS)


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run ``build`` or ``list``; 0 on success, 2 when the store is missing (or, for ``build``,
    holds no frames), 1 on a build error (message on stderr)."""
    from feature_store import datasets  # DuckDB and numpy only when the verb runs

    out = out or sys.stdout
    err = err or sys.stderr
    problem = fsio.store_problem(args.store, FRAMES.name if args.action == "build" else None)
    if problem:
        print(f"drivecast dataset {args.action}: {problem}", file=err)
        return 2
    if args.action == "list":
        found = datasets.list_datasets(args.store, args.out)
        for d in found:
            m = d.manifest
            print(f"{d.dataset_id}  {m['recipe']['name']} v{m['recipe']['version']}  "
                  f"{_counts(d.counts)}  {m['created_at']}", file=out)  # fmt: skip
        if not found:
            print(f"no datasets under {args.out or datasets.default_out_dir(args.store)}", file=err)
        return 0
    try:
        ds = datasets.build_dataset(
            args.store, args.recipe, args.past, args.future, args.stride, args.out, args.force
        )
    except (ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=err)
        return 1
    print(f"dataset {ds.dataset_id}{'  (reused)' if ds.reused else ''}", file=out)
    print(f"path {ds.path}", file=out)
    for split in DATASET_SPLITS:
        c = ds.manifest["counts"][split]
        print(f"{split} {c['windows']} windows ({c['segments']} segments)", file=out)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the verb on its own (``python -m feature_store.dataset_cli``)."""
    parser = argparse.ArgumentParser(prog="drivecast dataset", description=__doc__.splitlines()[0])
    configure(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
