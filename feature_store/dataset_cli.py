"""``drivecast dataset``: build training datasets from the store by recipe, list them.

    drivecast dataset build [--store DIR] [--recipe corrected|paper] [--past 10] [--future 5]
                            [--stride S] [--datasets DIR] [--force]
    drivecast dataset list  [--store DIR] [--datasets DIR]

``build`` prints the dataset id, its folder and the windows per split (``reused`` when the
same recipe over the same store files was built before and the build was skipped). ``list``
prints one line per dataset: id, recipe, windows per split, creation time.
"""

from __future__ import annotations

import argparse
import sys
from typing import TextIO

from drivecast.errors import RunFailed, UsageError, positive_int
from feature_store import fsio
from feature_store.recipes import DATASET_SPLITS, DEFAULT_RECIPE, RECIPES
from feature_store.schema import FRAMES

DEFAULT_STORE = "data/store"  # the ETL config's default store
# The datasets folder's flag on every verb that reads or writes datasets; --datasets-dir is
# its older name (and --out on dataset build and list).
DATASETS_FLAGS = ("--datasets", "--datasets-dir")


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's sub-commands and arguments."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    build = sub.add_parser("build", help="build (or find) a dataset of a recipe")
    build.add_argument("--store", default=DEFAULT_STORE, help="store root (default: %(default)s)")
    build.add_argument(
        "--recipe", choices=sorted(RECIPES), default=DEFAULT_RECIPE, help="default: %(default)s"
    )
    build.add_argument("--past", type=positive_int, help="observed frames per window (recipe: 10)")
    build.add_argument(
        "--future", type=positive_int, help="predicted frames per window (recipe: 5)"
    )
    build.add_argument(
        "--stride", type=positive_int, help="frames between window starts (recipe: 1)"
    )
    datasets_flag(build, "--out")
    build.add_argument("--force", action="store_true", help="rebuild even if already built")
    ls = sub.add_parser("list", help="list the built datasets")
    ls.add_argument("--store", default=DEFAULT_STORE, help="store root (default: %(default)s)")
    datasets_flag(ls, "--out")


def datasets_flag(parser: argparse.ArgumentParser, *older: str) -> None:
    """The datasets folder's flag (DATASETS_FLAGS, and a verb's ``older`` spellings)."""
    parser.add_argument(
        *DATASETS_FLAGS, *older, dest="datasets_dir", metavar="DIR", default=None,
        help="folder of dataset folders (default: STORE/datasets)",
    )  # fmt: skip


def _counts(counts: dict[str, int]) -> str:
    return " ".join(f"{s}={counts.get(s, 0)}" for s in DATASET_SPLITS)


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run ``build`` or ``list``; 0 on success. UsageError (exit 2) when the store is missing
    (or, for ``build``, holds no frames, or the recipe yields no window from them), RunFailed
    (exit 1) on a build error."""
    from feature_store import datasets  # DuckDB and numpy only when the verb runs

    out = out or sys.stdout
    err = err or sys.stderr
    problem = fsio.store_problem(args.store, FRAMES.name if args.action == "build" else None)
    if problem:
        raise UsageError(problem)
    if args.action == "list":
        found = datasets.list_datasets(args.store, args.datasets_dir)
        for d in found:
            m = d.manifest
            print(f"{d.dataset_id}  {m['recipe']['name']} v{m['recipe']['version']}  "
                  f"{_counts(d.counts)}  {m['created_at']}", file=out)  # fmt: skip
        if not found:
            print(
                f"no datasets under {args.datasets_dir or datasets.default_out_dir(args.store)}",
                file=err,
            )
        return 0
    try:
        ds = datasets.build_dataset(
            args.store,
            args.recipe,
            args.past,
            args.future,
            args.stride,
            args.datasets_dir,
            args.force,
        )
    except datasets.NoWindows as exc:  # the recipe asks for more than the store has
        raise UsageError(exc) from None
    except (ValueError, RuntimeError) as exc:  # the store's data do not make the dataset
        raise RunFailed(exc) from None
    print(f"dataset {ds.dataset_id}{'  (reused)' if ds.reused else ''}", file=out)
    print(f"path {ds.path}", file=out)
    for split in DATASET_SPLITS:
        c = ds.manifest["counts"][split]
        print(f"{split} {c['windows']} windows ({c['segments']} segments)", file=out)
    return 0
