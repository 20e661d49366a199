"""Learning curve: validation MAE x against the number of training segments, per model, with
95 % segment-bootstrap intervals and the paired difference to persist.

The recipe's dataset is built once (``build_dataset``, under the store's ``datasets/``) and its
numeric tensors once (``build_tensors``). The training segments are put in one order drawn
with ``--seed``; for each N of ``--segments`` the train split is cut to the first N of that
order (``training.data.restrict_train``: nested subsets, each larger set holds the smaller; the
input normaliser refitted on the subset), and each ``--model`` is fitted by the project's own
trainer (``trainer_for(spec).fit``: early-stopping and the search of target form and loss on
validation as ``drivecast train`` does; ``--quick`` fits small models for a few epochs and
searches nothing). Validation and test windows stay the same for every N; only the
validation split is predicted (``training.trainers.validation_predictions``, the Predictor
path), never the test split.

Per (N, model): validation MAE x (all windows and horizons) with its 95 % interval from 2,000
resamples of the validation segments, and MAE x minus persist's on the same windows (paired,
same resamples: training/uncertainty.py, training/report.py), and the fit's seconds. Rows are
printed as they come (progress on stderr); ``learning_curve.csv``, ``.md`` and ``.png`` (and
``.pdf``) go to ``--out``, rewritten as the run goes. With few validation segments (a store of
60 has 6-9) the intervals are wide: they say how much the validation split can tell apart.

    .venv/bin/python benchmarks/learning_curve.py --store data/store
    .venv/bin/python benchmarks/learning_curve.py --store S --quick --segments 5,10,20 \\
        --model persist,zero,lightgbm,nn
    # two runs side by side, one per core, then one curve of both:
    .venv/bin/python benchmarks/learning_curve.py --model persist,lstm_12 --out A ... &
    .venv/bin/python benchmarks/learning_curve.py --model persist,nn,lightgbm --out B ...
    .venv/bin/python benchmarks/learning_curve.py --merge A/learning_curve.csv \\
        B/learning_curve.csv --out C
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from training.uncertainty import Interval  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "data" / "bench" / "learning_curve"
DEFAULT_MODELS = "persist,zero,idm,lightgbm,nn,lstm_12,stacked"
DEFAULT_SEGMENTS = "10,20,40,80"
REFERENCE = "persist"
NAME = "learning_curve"
CSV_FIELDS = (
    "n_segments", "model", "train_windows", "val_mae_x", "val_mae_x_low", "val_mae_x_high",
    "delta_persist_x", "delta_persist_x_low", "delta_persist_x_high", "delta_excludes_zero",
    "fit_seconds", "target_form", "loss", "seed", "train_seed", "quick", "train_segments",
)  # fmt: skip


@dataclass
class Point:
    """One model fitted on the first ``n`` training segments, scored on validation."""

    n: int
    model: str
    segments: tuple[str, ...]
    train_windows: int
    mae: Interval  # of MAE x
    delta: Interval | None  # of MAE x - persist's; None for persist itself
    fit_seconds: float
    target_form: str
    loss: str


def segment_order(segments, seed: int) -> list[str]:
    """The training segments in one order drawn with ``seed``: the first N are subset N."""
    names = sorted(set(np.asarray(segments).tolist()))
    return [names[i] for i in np.random.default_rng(seed).permutation(len(names))]


def parse_counts(text: str) -> list[int]:
    try:
        counts = sorted({int(w) for w in text.split(",") if w.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"--segments takes N,N,... (got {text!r})") from None
    if not counts or counts[0] < 1:
        raise argparse.ArgumentTypeError(f"--segments takes positive numbers (got {text!r})")
    return counts


def fit_point(name: str, n: int, t, cfg, persist_ev):
    """Fit model ``name`` on tensors ``t`` (train already cut to ``n`` segments); its Point and
    validation Evaluation."""
    from training.evaluate import Evaluation
    from training.forms import Form
    from training.report import paired_difference
    from training.specs import MODELS
    from training.trainers import trainer_for, validation_predictions
    from training.uncertainty import segment_bootstrap

    spec = MODELS[name]
    t0 = time.perf_counter()
    fitted = trainer_for(spec).fit(spec, t, cfg)
    fit_s = time.perf_counter() - t0
    chosen = fitted.meta.get("target_form", ""), fitted.meta.get("loss", "")  # learned kinds
    form = Form(chosen[0] or "absolute", chosen[1])
    va = t.splits["val"]
    seg, ts, fi = t.window_keys("val")
    ev = Evaluation(name, "", t.dataset.dataset_id, t.target_names,
                    pred=validation_predictions(fitted, t, form), true=va.y.numpy(),
                    segment=seg, timestamp_micros=ts, frame_index=fi)  # fmt: skip
    mae = segment_bootstrap(ev.window_errors(), ev.segment)[0]
    delta = paired_difference(ev, persist_ev)[0] if persist_ev is not None else None
    tr = t.splits["train"]
    segments = tuple(sorted(set(tr.segment.tolist())))
    point = Point(n, name, segments, len(tr), mae, delta, fit_s, *chosen)
    return point, ev


def read_csv(path: str) -> tuple[list[Point], argparse.Namespace]:
    """The points of a ``learning_curve.csv`` and its run's ``seed``, ``train_seed`` and
    ``quick`` (a smoke run if any row says so), as ``write_csv`` takes them."""
    points, run = [], argparse.Namespace(seed="", train_seed="", quick=False)
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            num = {k: float(r[k]) for k in ("val_mae_x", "val_mae_x_low", "val_mae_x_high")}
            delta = None
            if r["delta_persist_x"] != "":
                delta = Interval(float(r["delta_persist_x"]), float(r["delta_persist_x_low"]),
                                 float(r["delta_persist_x_high"]))  # fmt: skip
            points.append(Point(
                int(r["n_segments"]), r["model"], tuple(r["train_segments"].split(";")),
                int(r["train_windows"]), Interval(num["val_mae_x"], num["val_mae_x_low"],
                num["val_mae_x_high"]), delta, float(r["fit_seconds"]), r["target_form"],
                r["loss"],
            ))  # fmt: skip
            run.seed, run.train_seed = r["seed"], r["train_seed"]
            run.quick = run.quick or r["quick"] == "True"
    return points, run


def merge(csvs: list[str], out: str) -> list[Point]:
    """One curve from runs that fitted different models on the same store, seed and N (run
    side by side, one per core): each (N, model) once, persist the same in every run (it
    fits nothing; a mismatch means the runs are not of one curve: ValueError)."""
    got: dict[tuple[int, str], Point] = {}
    runs = []
    for path in csvs:
        points, run = read_csv(path)
        runs.append(run)
        for p in points:
            old = got.setdefault((p.n, p.model), p)
            if old is not p and (old.model != REFERENCE or old.mae != p.mae):
                raise ValueError(f"{path}: N = {p.n} {p.model} is in another run too")
    points = sorted(got.values(), key=lambda p: (p.n, p.model != REFERENCE))
    os.makedirs(out, exist_ok=True)
    stem = os.path.join(out, NAME)
    quick = any(run.quick for run in runs)
    # the first run's seeds, as merged
    args = argparse.Namespace(seed=runs[0].seed, train_seed=runs[0].train_seed, quick=quick)
    write_csv(points, stem + ".csv", args)
    write_md(points, stem + ".md", [f"merged from {', '.join(csvs)}"], quick)
    plot(points, stem + ".png", quick)
    return points


def row_text(p: Point) -> str:
    delta = "–"
    if p.delta is not None:
        delta = p.delta.text(3, signed=True) + ("" if p.delta.excludes_zero else " (noise)")
    return (f"| {p.n} | {p.train_windows:,} | {p.model} | {p.mae.text(3)} | {delta} "
            f"| {p.fit_seconds:.1f} |")  # fmt: skip


HEADER = ("| N | train windows | model | val MAE x [95 % CI] | Δ vs persist [95 % CI] | fit s |\n"
          "|---|---|---|---|---|---|")  # fmt: skip


def write_csv(points: list[Point], path: str, args) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS)
        w.writeheader()
        for p in points:
            d = p.delta
            w.writerow({
                "n_segments": p.n, "model": p.model, "train_windows": p.train_windows,
                "val_mae_x": p.mae.value, "val_mae_x_low": p.mae.low, "val_mae_x_high": p.mae.high,
                "delta_persist_x": d.value if d else "", "delta_persist_x_low": d.low if d else "",
                "delta_persist_x_high": d.high if d else "",
                "delta_excludes_zero": d.excludes_zero if d else "",
                "fit_seconds": round(p.fit_seconds, 3), "target_form": p.target_form,
                "loss": p.loss, "seed": args.seed, "train_seed": args.train_seed,
                "quick": args.quick, "train_segments": ";".join(p.segments),
            })  # fmt: skip
    os.replace(tmp, path)


def write_md(points: list[Point], path: str, lines: list[str], quick: bool) -> None:
    head = ["# Learning curve: validation MAE x against training segments", ""]
    if quick:
        head += ["**Smoke run (`--quick`: small models, few epochs, no form search): a check "
                 "that the script runs, not a result.**", ""]  # fmt: skip
    body = [HEADER, *(row_text(p) for p in points), ""]
    notes = [
        "MAE x: m/s², over every validation window and horizon. Intervals: 95 %, 2,000 "
        "resamples of the validation segments; Δ is paired (the same windows and resamples), "
        "'(noise)' where its interval holds zero. fit s: the trainer's fit, its form search "
        "included.",
    ]
    with open(path + ".tmp", "w") as f:
        f.write("\n".join(head + [f"- {line}" for line in lines] + [""] + body + notes) + "\n")
    os.replace(path + ".tmp", path)


def plot(points: list[Point], path: str, quick: bool) -> list[str]:
    """MAE x (left) and Δ vs persist (right) against N on a log axis, a line and 95 % band
    per model (the report's colours, training/figures.py), persist in black dashes."""
    from matplotlib.ticker import FixedLocator, NullLocator

    from training.figures import UNIT, pyplot, save, style
    from training.specs import MODEL_NAMES

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.0))
    names = list(dict.fromkeys(p.model for p in points))
    ns = sorted({p.n for p in points})
    for name in names:
        ps = sorted((p for p in points if p.model == name), key=lambda p: p.n)
        n = np.array([p.n for p in ps])
        if name == REFERENCE:
            look = {"color": "black", "ls": "--", "lw": 2.0, "marker": "s"}
        else:
            look = style(MODEL_NAMES.index(name)) | {"lw": 1.5}
        for ax, key in ((axes[0], "mae"), (axes[1], "delta")):
            iv = [getattr(p, key) for p in ps]
            if name == REFERENCE and key == "delta":
                ax.axhline(0.0, label=name, **{k: v for k, v in look.items() if k != "marker"})
                continue
            ax.plot(n, [i.value for i in iv], ms=4, label=name, **look)
            ax.fill_between(n, [i.low for i in iv], [i.high for i in iv],
                            color=look["color"], alpha=0.15, lw=0)  # fmt: skip
    for ax, what in ((axes[0], f"validation MAE x ({UNIT})"),
                     (axes[1], f"MAE x − persist's ({UNIT})")):  # fmt: skip
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(FixedLocator(ns))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticklabels([str(n) for n in ns])
        ax.set_xlabel("training segments (nested subsets)")
        ax.set_ylabel(what)
    smoke = " — smoke run (--quick), not a result" if quick else ""
    axes[0].set_title(f"validation MAE x, 95 % segment-bootstrap bands{smoke}", fontsize=9)
    axes[1].set_title("paired difference to persist (below 0: better)", fontsize=9)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return save(fig, path)


def main(argv: list[str] | None = None) -> int:
    from feature_store.dataset_cli import datasets_flag
    from feature_store.fsio import local_output_arg
    from feature_store.recipes import DEFAULT_RECIPE, RECIPES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="data/store", help="an ETL'd store")
    ap.add_argument("--recipe", default=DEFAULT_RECIPE, choices=sorted(RECIPES))
    datasets_flag(ap)
    ap.add_argument("--segments", type=parse_counts, default=DEFAULT_SEGMENTS,
                    help=f"numbers of training segments (default {DEFAULT_SEGMENTS})")  # fmt: skip
    ap.add_argument("--model", default=DEFAULT_MODELS, help=f"default {DEFAULT_MODELS}")
    ap.add_argument("--seed", type=int, default=0, help="draws the order of training segments")
    ap.add_argument("--train-seed", type=int, default=0, help="the models' (TrainingConfig)")
    ap.add_argument("--target", default="search", choices=["search", "absolute", "residual"])
    ap.add_argument("--loss", default="search", choices=["search", "mse", "l1", "huber"])
    ap.add_argument("--out", type=local_output_arg, default=str(DEFAULT_OUT))
    ap.add_argument("--threads", type=int, default=1, help="torch and tree threads (default 1)")
    ap.add_argument("--quick", action="store_true", help="smoke run: small models, few epochs")
    ap.add_argument("--merge", nargs="+", metavar="CSV", default=None,
                    help="fit nothing: one curve (csv, md, png in --out) from the learning_curve"
                    ".csv of runs of other models on the same store and seed")  # fmt: skip
    args = ap.parse_args(argv)
    if args.merge:
        try:
            points = merge(args.merge, args.out)
        except (OSError, ValueError, KeyError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(HEADER + "\n" + "\n".join(row_text(p) for p in points))
        return 0

    from training.specs import MODELS

    names = [w.strip() for w in args.model.split(",") if w.strip()]
    bad = [n for n in names if n not in MODELS]
    if bad or not names:
        ap.error(f"unknown model {bad[0]!r}; one of {', '.join(MODELS)}" if bad else
                 "name at least one model")  # fmt: skip
    fed = [n for n in names if MODELS[n].cameras or MODELS[n].images]
    if fed:
        ap.error(f"{', '.join(fed)}: camera and image models are not on the curve (numeric "
                 "tensors only)")  # fmt: skip
    from feature_store.fsio import store_problem
    from feature_store.schema import FRAMES

    problem = store_problem(args.store, FRAMES.name)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2

    import torch

    from feature_store.datasets import build_dataset
    from training.config import TrainingConfig
    from training.data import build_tensors, restrict_train

    torch.set_num_threads(args.threads)
    cfg = TrainingConfig(store=args.store, recipe=args.recipe, quick=args.quick,
                         threads=args.threads, tree_jobs=args.threads,
                         train_seed=args.train_seed, target=args.target,
                         loss=args.loss)  # fmt: skip

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    ds = build_dataset(args.store, args.recipe, out_dir=args.datasets_dir)
    full = build_tensors(ds)
    order = segment_order(full.splits["train"].segment, args.seed)
    va = full.splits["val"]
    n_val = len(set(va.segment.tolist()))
    say(f"dataset {ds.dataset_id} in {time.perf_counter() - t0:.1f} s: {len(order)} training "
        f"segments ({len(full.splits['train']):,} windows), validation {n_val} segments "
        f"({len(va):,} windows)")  # fmt: skip
    if not len(va):
        print("error: the dataset has no validation window to score on", file=sys.stderr)
        return 1
    counts = [n for n in args.segments if n <= len(order)]
    if len(counts) < len(args.segments):
        left = [str(n) for n in args.segments if n > len(order)]
        say(f"N = {', '.join(left)}: only {len(order)} training segments; left out")
    if not counts:
        print(f"error: no N of --segments fits {len(order)} training segments", file=sys.stderr)
        return 1

    os.makedirs(args.out, exist_ok=True)
    paths = {ext: os.path.join(args.out, f"{NAME}.{ext}") for ext in ("csv", "md", "png")}
    lines = [
        "command: `" + " ".join(["benchmarks/learning_curve.py", *(argv or sys.argv[1:])]) + "`",
        f"date: {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, load {os.getloadavg()[0]:.1f}, "
        f"{args.threads} thread(s)",
        f"store `{args.store}`, dataset `{ds.dataset_id}` (recipe {ds.recipe.name})",
        f"{len(order)} training segments ({len(full.splits['train']):,} windows); subsets: the "
        f"first N of one order drawn with seed {args.seed}; model seed {args.train_seed}",
        f"validation: {n_val} segments, {len(va):,} windows (the same for every N); test not read",
    ]
    print(("SMOKE RUN (--quick): not a result\n" if args.quick else "") + HEADER, flush=True)
    points: list[Point] = []
    for n in counts:
        t = restrict_train(full, order[:n])
        say(f"N = {n}: {len(t.splits['train']):,} train windows")
        ref, ref_ev = fit_point(REFERENCE, n, t, cfg, None)  # the differences' reference
        for name in sorted(names, key=lambda m: m != REFERENCE):  # persist first, if named
            if name == REFERENCE:
                p = ref
            else:
                say(f"N = {n}: fitting {name}")
                p, _ = fit_point(name, n, t, cfg, ref_ev)
            points.append(p)
            print(row_text(p), flush=True)
            write_csv(points, paths["csv"], args)
        write_md(points, paths["md"], lines, args.quick)
        plot(points, paths["png"], args.quick)
    say(f"wrote {', '.join(paths.values())} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
