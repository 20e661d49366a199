"""The report: the paper's MAE table with ours beside, with intervals, baselines, timings, plots.

``write_report(registry, out_dir, dataset_id=None)`` reports the models evaluated on one
dataset (default: the dataset of the newest trained model), the newest version of each, and
writes to ``out_dir`` (default ``data/reports``)::

    report.md            the tables below, the orderings, the figures
    mae.csv              test MAE per target with its 95 % segment-bootstrap interval, RMSE,
                         the paper's figures beside; the trivial baselines first
    differences.csv      each model's MAE difference to persist and to lstm_12, with intervals
    mae_by_horizon.csv   each model's MAE x at each horizon 1..P with its interval, and its
                         paired difference to persist there with its interval
    timing.csv           wall time and what it is made of: data preparation, embedding, fit
                         (in epochs and outside them), evaluation and registration
    learning_curve.csv   only when models of the report's recipe are on two datasets or more:
                         test MAE x per dataset (its training segments) and model
    *.png + *.pdf        learning curves (loss per epoch), predicted vs true, MAE by horizon
                         (persist black and dashed, every model with its band), the time plot;
                         learning_curve (MAE x against training segments) with its CSV
    closed_loop_*.png    only when drivecast simulate has results for the report's dataset:
                         its figures, copied (training/closed_loop.py)

**MAE x by horizon** (``horizon_table``): the first target's MAE at each predicted frame, and
each model's paired difference to persist there (``paired_difference`` over
``x_by_horizon``); below it, at which horizons each learned model beats persist, is within
noise or is worse (``horizon_orderings``, ``Interval.sign``).

**The learning curve** (``learning_curve``): every dataset of the report's recipe (its
``recipe_id``) that models of the registry (of ``store``'s datasets, when given) were trained
and evaluated on; per dataset, the newest version of each model trained on it, its MAE x on
that dataset's own test split with the interval, against the dataset manifest's count of
training segments. Drawn, tabled and written only with two datasets or more (an earlier
report's learning_curve files are removed otherwise); a dataset whose manifest is not found is
named, not drawn.

**Closed loop** (training/closed_loop.py): the latest ``drivecast simulate`` results on the
report's dataset, found in ``simulations`` by dataset id: its table and figures as it wrote
them (nothing recomputed), the command and its time, the versions that are not the report's;
without results, one line saying how to produce them.

Honest by construction: ``persist`` and ``zero`` are rows like any other; every MAE has a
segment-bootstrap interval (training/uncertainty.py) and every difference is paired on the
windows both models predicted; an ordering is stated only when its interval excludes zero;
a learned model that does not beat persistence is named as such; a report containing a
``--quick`` model says so at the top and beside each such row.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from feature_store import fsio
from feature_store.kinematics import NOMINAL_DT_S
from training import closed_loop, figures
from training.evaluate import Evaluation, load_evaluation, metrics
from training.registry import PREDICTIONS, Entry, Registry
from training.specs import MODELS, TRIVIAL
from training.uncertainty import Interval, ordering, segment_bootstrap

DEFAULT_OUT = os.path.join("data", "reports")
QUICK = "QUICK: smoke run, not a result"
PERSIST = "persist"
REFERENCES = (PERSIST, "lstm_12")
NO_PERSIST = "persist is not in this report: train it (drivecast train --model persist)"
LEARNING_CURVE = "learning_curve"  # .png, .pdf, .csv: written only with >= 2 datasets
# our model name -> (the paper's row label, paper MAE x, paper MAE y, paper training hours)
PAPER_ROWS: dict[str, tuple[str, float | None, float | None, float | None]] = {
    "persist": ("persistence (not in the paper)", None, None, None),
    "zero": ("zero (not in the paper)", None, None, None),
    "idm": ("IDM (not in the paper)", None, None, None),
    "nn": ("NN", 0.4014, 0.4312, None),
    "xgboost": ("XGBoost", 0.3502, 0.3537, None),
    "lightgbm": ("LightGBM", 0.3459, 0.3444, None),
    "stacked": ("Stacked linear", 0.3623, 0.3222, None),
    "lstm_12": ("LSTM 12 features", 0.3179, 0.3088, 1.8),
    "cnn": ("CNN", 0.3272, 0.3123, None),
    "nn_cnn": ("NN+CNN", 0.2985, 0.2802, None),
    "lstm_front": ("LSTM + front camera", 0.1379, 0.1278, 9.0),
    "lstm_all": ("LSTM + all cameras", 0.1327, 0.1363, 37.8),
    "lstm_front-cnnenc": ("LSTM + front camera (store-trained encoder)", 0.1379, 0.1278, 9.0),
    "lstm_all-cnnenc": ("LSTM + all cameras (store-trained encoder)", 0.1327, 0.1363, 37.8),
}
# The paper's claims, checked on our data: (a, b) reads "a beats b".
PAPER_CLAIMS = (
    ("lstm_front", "lstm_12"),
    ("lstm_front-cnnenc", "lstm_12"),
    ("lstm_all", "lstm_12"),
    ("lstm_12", "nn"),
    ("lstm_12", "xgboost"),
    ("lstm_12", "lightgbm"),
    ("lstm_12", "stacked"),
    ("lstm_12", "idm"),
)


class NoModels(LookupError):
    """Nothing to report: no registered model (or none on the dataset asked for)."""

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class Row:
    """One model of the report: its entry, metadata and evaluation on the report's dataset."""

    model: str
    entry: Entry
    meta: dict[str, Any]
    ev: Evaluation

    @property
    def quick(self) -> bool:
        """A learned model trained with ``--quick`` (the trivial baselines have no quick mode)."""
        return self.learned and bool(self.meta.get("options", {}).get("quick"))

    @property
    def learned(self) -> bool:
        return MODELS[self.model].kind != TRIVIAL if self.model in MODELS else True


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _candidates(registry: Registry, store: str | None) -> list[Entry]:
    """Every version of a reported model (trained on a dataset of ``store``, when given: the
    store named any way, feature_store.datasets.of_store)."""
    from feature_store.datasets import of_store

    found = []
    for name in registry.names():
        if name not in MODELS:
            continue
        for e in registry.versions(name):
            if store is None or of_store(e.meta(), store):
                found.append(e)
    return found


def collect(
    registry: Registry, dataset_id: str | None = None, store: str | None = None
) -> tuple[str, list[Row]]:
    """``(dataset id, rows)``: the newest version of each model evaluated on the dataset
    (default: the newest trained model's), in the report's order (trivial baselines first)."""
    entries = _candidates(registry, store)
    where = registry.root + (f" for the store {store}" if store else "")
    if not entries:
        raise NoModels(f"no models in {where}: run drivecast train")
    if dataset_id is None:
        newest = max(entries, key=lambda e: (e.meta().get("created_at", ""), e.path))
        dataset_id = newest.meta()["dataset_id"]
    rows = []
    for name in MODELS:
        for e in reversed([e for e in entries if e.name == name]):
            folder = e.evaluation_dir(dataset_id)
            if fsio.exists(fsio.join(folder, PREDICTIONS)):
                rows.append(Row(name, e, e.meta(), load_evaluation(e, dataset_id)))
                break
    if not rows:
        known = sorted({d for e in entries for d in (e.meta().get("dataset_id"),
                                                     *e.evaluated_datasets()) if d})  # fmt: skip
        if dataset_id not in known and not _built(store, dataset_id):
            raise NoModels(
                f"no dataset {dataset_id!r}: no model in {where} was trained or evaluated on "
                f"it (theirs: {', '.join(known) or 'none'}; drivecast dataset list shows a "
                "store's)"
            )
        raise NoModels(
            f"no model in {where} is evaluated on dataset {dataset_id}: "
            f"run drivecast evaluate --dataset {dataset_id}"
        )
    return dataset_id, rows


def _built(store: str | None, dataset_id: str) -> bool:
    """Whether ``store`` (None: unknown) holds a built dataset ``dataset_id``."""
    if store is None:
        return False
    from feature_store import fsio
    from feature_store.datasets import MANIFEST, default_out_dir

    return fsio.isfile(fsio.join(default_out_dir(store), dataset_id, MANIFEST))


# ---------------------------------------------------------------------------- statistics


def _keys(ev: Evaluation) -> np.ndarray:
    return np.char.add(np.char.add(ev.segment.astype(str), "\x00"), ev.timestamp_micros.astype(str))


def shared_windows(a: Evaluation, b: Evaluation) -> tuple[np.ndarray, np.ndarray]:
    """Indices into ``a`` and ``b`` of the windows both predicted (same segment and time)."""
    ia, ib = np.intersect1d(_keys(a), _keys(b), return_indices=True)[1:]
    if len(ia) == 0:
        raise ValueError(f"{a.model} and {b.model} share no test window")
    return ia, ib


def paired_difference(
    a: Evaluation,
    b: Evaluation,
    errors: Callable[[Evaluation], np.ndarray] = Evaluation.window_errors,
) -> list[Interval]:
    """MAE(a) - MAE(b) on the windows both predicted, with the interval, per column of
    ``errors(ev)`` (W, C): per target by default, per horizon with ``x_by_horizon``."""
    ia, ib = shared_windows(a, b)
    diff = errors(a)[ia] - errors(b)[ib]  # (W', C)
    return segment_bootstrap(diff, a.segment[ia])


def x_by_horizon(ev: Evaluation) -> np.ndarray:
    """(W, P) each window's absolute error of the first target (x) at each horizon."""
    return ev.horizon_errors(0)


def intervals(rows: list[Row]) -> dict[str, list[Interval]]:
    """Each model's MAE per target with its interval."""
    return {r.model: segment_bootstrap(r.ev.window_errors(), r.ev.segment) for r in rows}


def horizon_intervals(rows: list[Row]) -> dict[str, list[list[Interval]]]:
    """Each model's MAE per target (outer list) and horizon 1..P (inner) with its interval."""
    return {
        r.model: [
            segment_bootstrap(r.ev.horizon_errors(k), r.ev.segment)
            for k in range(len(r.ev.target_names))
        ]
        for r in rows
    }


def horizon_differences(rows: list[Row]) -> dict[str, list[Interval]]:
    """Each model's paired MAE x difference to persist per horizon ({} without persist)."""
    by = {r.model: r for r in rows}
    if PERSIST not in by:
        return {}
    ref = by[PERSIST].ev
    return {
        r.model: paired_difference(r.ev, ref, x_by_horizon)
        for r in rows
        if r.model != PERSIST and r.ev.pred.shape[1] == ref.pred.shape[1]
    }


def differences(rows: list[Row]) -> dict[str, dict[str, list[Interval]]]:
    """``{reference: {model: [Interval per target]}}`` against persist and lstm_12."""
    by = {r.model: r for r in rows}
    out: dict[str, dict[str, list[Interval]]] = {}
    for ref in REFERENCES:
        if ref in by:
            out[ref] = {
                r.model: paired_difference(r.ev, by[ref].ev)
                for r in rows
                if r.model != ref and len(r.ev.target_names) == len(by[ref].ev.target_names)
            }
    return out


def orderings(rows: list[Row], diffs: dict[str, dict[str, list[Interval]]]) -> list[str]:
    """The report's "Orderings" section: persistence first, then the paper's claims."""
    targets = rows[0].ev.target_names
    lines = [
        "An order is stated only when the 95 % segment-bootstrap interval of the paired MAE "
        "difference excludes zero; otherwise it is **within noise**.",
        "",
        "### Against persistence",
        "",
    ]
    vs_persist = diffs.get("persist", {})
    not_beating = []
    for r in rows:
        if r.model == "persist" or r.model not in vs_persist:
            continue
        for k, d in enumerate(vs_persist[r.model]):
            lines.append(
                f"- {figures.axis_label(targets[k], k)}: {ordering(r.model, 'persist', d)}"
            )
            if r.learned and d.sign >= 0:
                not_beating.append(
                    (
                        r.model,
                        figures.axis_label(targets[k], k),
                        "worse" if d.sign > 0 else "within noise",
                    )
                )
    if PERSIST not in {r.model for r in rows}:
        lines.append(f"- {NO_PERSIST}")
    lines.append("")
    if not_beating:
        lines.append(
            "**Learned models that do not beat persistence:** "
            + "; ".join(f"{m} on {t} ({why})" for m, t, why in not_beating)
            + "."
        )
    elif vs_persist:
        lines.append("Every learned model beats persistence on every target.")
    by = {r.model: r for r in rows}
    claims = [(a, b) for a, b in PAPER_CLAIMS if a in by and b in by]
    if not claims:  # no heading over nothing: say which models the paper's claims compare
        pairs = ", ".join(f"{a} vs {b}" for a, b in PAPER_CLAIMS)
        return lines + ["", f"The paper's orderings compare {pairs}: no pair is in this report."]
    lines += ["", "### The paper's orderings", ""]
    for a, b in claims:
        d = paired_difference(by[a].ev, by[b].ev)
        for k, iv in enumerate(d):
            lines.append(
                f"- {figures.axis_label(targets[k], k)}: {ordering(a, b, iv)}"
                f" (the paper: {a} beats {b})"
            )
    return lines


def quick_note(rows: list[Row]) -> str:
    """The report's top line when a learned model was a ``--quick`` smoke run ("" if none).
    Counted among the learned models: the trivial baselines are not trained at all."""
    quick = [r.model for r in rows if r.quick]
    if not quick:
        return ""
    learned = [r for r in rows if r.learned]
    if len(quick) == len(learned) == 1:
        who = f"The one learned model, {quick[0]}, was"
    elif len(quick) == len(learned):
        who = f"All {len(learned)} learned models ({', '.join(quick)}) were"
    else:
        was = "was" if len(quick) == 1 else "were"
        who = f"{len(quick)} of the {len(learned)} learned models ({', '.join(quick)}) {was}"
    return (
        f"> **{QUICK}.** {who} trained with `--quick` (a few epochs, small models). Their "
        "figures test the pipeline, not the models."
    )


# ---------------------------------------------------------------------------- tables


def _table(header: list[str], body: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in body]


def _write_csv(path: str, header: list[str], body: list[list[Any]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(body)


def _axes(rows: list[Row]) -> list[str]:
    return list("xyz"[: max(len(r.ev.target_names) for r in rows)])


def mae_table(rows: list[Row], cis: dict[str, list[Interval]]):
    """``(md header, md body, csv header, csv body)`` of the MAE table."""
    axes = _axes(rows)
    paper = ["paper row", "paper MAE x", "paper MAE y"]
    tail = [*[f"RMSE {a}" for a in axes], "test windows", "test segments"]
    md_h = ["model", "note", *paper, *[f"MAE {a} [95 % CI]" for a in axes], *tail,
            "embedding model"]  # fmt: skip
    csv_h = ["model", "version", "note", "quick", *paper,
             *[c for a in axes for c in (f"MAE {a}", f"MAE {a} low", f"MAE {a} high")], *tail,
             "dataset", "embedding model"]  # fmt: skip
    md_b, csv_b = [], []
    for r in rows:
        label, px, py, _ = PAPER_ROWS.get(r.model, (r.model, None, None, None))
        m = metrics(r.ev.pred, r.ev.true)
        ci = cis[r.model] + [None] * (len(axes) - len(cis[r.model]))
        note = QUICK if r.quick else ""
        n_seg = len(set(r.ev.segment.tolist()))
        md_b.append(
            [
                r.model,
                note,
                label,
                _fmt(px),
                _fmt(py),
                *[c.text() if c else "–" for c in ci],
                *[_fmt(m.get(f"rmse_{a}")) for a in axes],
                str(len(r.ev.pred)),
                str(n_seg),
                r.meta.get("embedding_model_id") or "",
            ]
        )
        csv_b.append(
            [
                r.model,
                r.entry.version,
                note,
                r.quick,
                label,
                _fmt(px),
                _fmt(py),
                *[
                    _fmt(v)
                    for c in ci
                    for v in ((c.value, c.low, c.high) if c else (None, None, None))
                ],
                *[_fmt(m.get(f"rmse_{a}")) for a in axes],
                len(r.ev.pred),
                n_seg,
                r.ev.dataset_id,
                r.meta.get("embedding_model_id") or "",
            ]
        )
    return md_h, md_b, csv_h, csv_b


def difference_table(rows: list[Row], diffs: dict[str, dict[str, list[Interval]]]):
    """``(md header, md body, csv header, csv body)`` of the differences to the references."""
    axes = _axes(rows)
    refs = [ref for ref in REFERENCES if ref in diffs]
    md_h = ["model", *[f"Δ MAE {a} vs {ref}" for ref in refs for a in axes]]
    csv_h = [
        "model",
        *[f"{c} {a} vs {ref}" for ref in refs for a in axes for c in ("diff", "low", "high")],
    ]
    md_b, csv_b = [], []
    for r in rows:
        cells, raw = [], []
        for ref in refs:
            d = diffs[ref].get(r.model)
            for k in range(len(axes)):
                iv = d[k] if d and k < len(d) else None
                cells.append(iv.text(signed=True) if iv else "–")
                raw += _csv_cells([iv])
        md_b.append([r.model + (" (QUICK)" if r.quick else ""), *cells])
        csv_b.append([r.model, *raw])
    return md_h, md_b, csv_h, csv_b


def _horizon_labels(rows: list[Row]) -> list[str]:
    """``h1 (0.1 s)`` .. ``hP``: the horizons, frames after the last observed one."""
    p = max(r.ev.pred.shape[1] for r in rows)
    return [f"h{h} ({h * NOMINAL_DT_S:.1f} s)" for h in range(1, p + 1)]


def horizon_table(
    rows: list[Row], hcis: dict[str, list[list[Interval]]], hdiffs: dict[str, list[Interval]]
):
    """``(md header, md body, Δ md header, Δ md body, csv header, csv body)`` of the "MAE x by
    horizon" section: each model's MAE x at each horizon with its interval, and each model's
    paired difference to persist there (the Δ table: every model but persist)."""
    labels = _horizon_labels(rows)
    md_h = ["model", *labels]
    dmd_h = ["model", *[f"Δ {h} vs persist" for h in labels]]
    steps = [f"h{h}" for h in range(1, len(labels) + 1)]
    csv_h = [
        "model",
        "version",
        "quick",
        *[f"MAE x {h}{c}" for h in steps for c in ("", " low", " high")],
        *[f"{c} x {h} vs persist" for h in steps for c in ("diff", "low", "high")],
    ]
    md_b, dmd_b, csv_b = [], [], []
    for r in rows:
        name = r.model + (" (QUICK)" if r.quick else "")
        mae = (hcis[r.model][0] + [None] * len(labels))[: len(labels)]
        diff = (hdiffs.get(r.model, []) + [None] * len(labels))[: len(labels)]
        md_b.append([name, *[c.text() if c else "–" for c in mae]])
        if r.model in hdiffs:
            dmd_b.append([name, *[c.text(signed=True) if c else "–" for c in diff]])
        csv_b.append([r.model, r.entry.version, r.quick, *_csv_cells(mae), *_csv_cells(diff)])
    return md_h, md_b, dmd_h, dmd_b, csv_h, csv_b


def _csv_cells(cis: list[Interval | None]) -> list[str]:
    """value, low, high of each interval ("–" for none), as the CSVs write them."""
    return [_fmt(v) for c in cis for v in ((c.value, c.low, c.high) if c else (None,) * 3)]


def _horizon_list(steps: list[int]) -> str:
    return ", ".join(f"h{h}" for h in steps)


def horizon_orderings(rows: list[Row], hdiffs: dict[str, list[Interval]]) -> list[str]:
    """The lines below the horizon tables: at which horizons each learned model beats persist
    (the interval of the paired difference below zero), is worse, or is within noise."""
    if PERSIST not in {r.model for r in rows}:
        return [f"- {NO_PERSIST}"]
    lines = []
    for r in rows:
        if not r.learned or r.model not in hdiffs:
            continue
        at: dict[int, list[int]] = {-1: [], 0: [], 1: []}
        for h, d in enumerate(hdiffs[r.model], start=1):
            at[d.sign].append(h)
        parts = [f"beats persist at {_horizon_list(at[-1]) if at[-1] else 'no horizon'}"]
        if at[0]:
            parts.append(f"within noise at {_horizon_list(at[0])}")
        if at[1]:
            parts.append(f"worse than persist at {_horizon_list(at[1])}")
        lines.append(f"- {r.model}{' (QUICK)' if r.quick else ''} " + "; ".join(parts) + ".")
    return lines or ["No learned model is in this report beside persist."]


def timing_table(rows: list[Row]):
    """``(header, body)``: wall time and its parts, which add up (``other`` is the rest)."""
    header = [
        "model",
        "wall s",
        "data prep s",
        "embedding s",
        "fit s",
        "epochs",
        "s / epoch",
        "in epochs s",
        "fit outside epochs s",
        "evaluate s",
        "register s",
        "other s",
        "paper hours",
    ]
    body = []
    for r in rows:
        tm = r.meta.get("timing", {})
        parts = [
            tm.get(k)
            for k in (
                "data_seconds",
                "embedding_seconds",
                "fit_seconds",
                "evaluate_seconds",
                "register_seconds",
            )
        ]
        wall = tm.get("wall_seconds")
        other = wall - sum(p or 0.0 for p in parts) if wall is not None else None
        in_ep = tm.get("epochs_seconds")
        outside = tm["fit_seconds"] - in_ep if in_ep is not None else None
        body.append(
            [
                r.model,
                _fmt(wall, 2),
                _fmt(parts[0], 2),
                _fmt(parts[1], 2),
                _fmt(parts[2], 2),
                _fmt(tm.get("epochs")),
                _fmt(tm.get("seconds_per_epoch"), 3),
                _fmt(in_ep, 2),
                _fmt(outside, 2),
                _fmt(parts[3], 2),
                _fmt(parts[4], 2),
                _fmt(other, 2),
                _fmt(PAPER_ROWS.get(r.model, (0, 0, 0, None))[3], 1),
            ]
        )
    return header, body


# ---------------------------------------------------------------------------- learning curve


@dataclass(frozen=True)
class CurvePoint:
    """One point of the learning curve: the newest version of ``model`` trained on dataset
    ``dataset_id``, its test MAE x on that dataset's own test split with the interval."""

    dataset_id: str
    train_segments: int
    test_segments: int
    model: str
    version: str
    quick: bool
    mae_x: Interval


def learning_curve(
    registry: Registry, recipe_id: str, store: str | None = None
) -> tuple[list[CurvePoint], list[str]]:
    """``(points, datasets left out)`` of recipe ``recipe_id`` over every dataset that models
    of the registry (of ``store``'s datasets, when given) were trained and evaluated on: per
    dataset, the newest version of each model trained on it, with its own evaluation. The
    training segments are the dataset manifest's (feature_store.datasets); a dataset whose
    manifest is not found (a store moved or deleted) is left out, named in the second list."""
    from feature_store.datasets import find_dataset

    newest: dict[str, dict[str, Entry]] = {}  # dataset id -> model -> its newest version there
    for e in _candidates(registry, store):  # each model's versions oldest first
        meta = e.meta()
        if meta.get("recipe_id") == recipe_id and fsio.exists(fsio.join(e.path, PREDICTIONS)):
            newest.setdefault(meta["dataset_id"], {})[e.name] = e
    points, left_out = [], []
    for did, entries in sorted(newest.items()):
        meta = next(iter(entries.values())).meta()
        try:
            ds = find_dataset(meta, store or meta.get("store") or os.curdir)
        except FileNotFoundError:
            left_out.append(did)
            continue
        rows = [Row(m, e, e.meta(), load_evaluation(e)) for m, e in entries.items()]
        cis = intervals(rows)
        points += [
            CurvePoint(
                dataset_id=did,
                train_segments=ds.segment_counts["train"],
                test_segments=len(set(r.ev.segment.tolist())),
                model=r.model,
                version=r.entry.version,
                quick=r.quick,
                mae_x=cis[r.model][0],
            )
            for r in rows
        ]
    order = {m: i for i, m in enumerate(MODELS)}
    points.sort(key=lambda p: (p.train_segments, p.dataset_id, order[p.model]))
    return points, left_out


def learning_curve_section(
    points: list[CurvePoint], left_out: list[str], recipe: str, target: str
) -> list[str]:
    """The report's learning-curve section: what a point is, a table of MAE x per model
    (rows) and dataset (columns, fewest training segments first), the datasets left out."""
    datasets = list(dict.fromkeys((p.dataset_id, p.train_segments) for p in points))
    cell = {(p.model, p.dataset_id): p for p in points}
    header = ["model", *[f"{n} train segments ({did})" for did, n in datasets]]
    body = []
    for m in [m for m in MODELS if any(p.model == m for p in points)]:
        mine = [cell.get((m, did)) for did, _ in datasets]
        name = m + (" (QUICK)" if any(p.quick for p in mine if p) else "")
        body.append([name, *[p.mae_x.text() if p else "–" for p in mine]])
    lines = [
        "## Learning curve: test MAE x against training segments (m/s²)",
        "",
        f"Recipe {recipe}, {len(datasets)} datasets. Each cell is the newest version of the "
        f"model trained on that dataset, its MAE of {target} on that dataset's own test "
        "split with the 95 % segment-bootstrap interval; training segments are the dataset "
        "manifest's train split (validation segments not counted). The test segments differ "
        "from dataset to dataset, so a step along a row mixes more training data with another "
        "test set: compare a model with persist within a column.",
        "",
        *_table(header, body),
        "",
    ]
    if left_out:
        lines += [
            f"Left out (their dataset's manifest is not found, so their training segments are "
            f"unknown): {', '.join(left_out)}.",
            "",
        ]
    return lines


# ---------------------------------------------------------------------------- the report


def write_report(
    registry: Registry,
    out_dir: str = DEFAULT_OUT,
    dataset_id: str | None = None,
    store: str | None = None,
    simulations: str = closed_loop.DEFAULT_SIMULATIONS,
) -> str:
    """Write the report files to ``out_dir``; returns the markdown path. NoModels when there
    is nothing to report. ``simulations``: the folder of drivecast simulate's results."""
    dataset_id, rows = collect(registry, dataset_id, store)
    os.makedirs(out_dir, exist_ok=True)
    cis = intervals(rows)
    diffs = differences(rows)
    md_h, md_b, csv_h, csv_b = mae_table(rows, cis)
    dmd_h, dmd_b, dcsv_h, dcsv_b = difference_table(rows, diffs)
    hcis, hdiffs = horizon_intervals(rows), horizon_differences(rows)
    hmd_h, hmd_b, hdmd_h, hdmd_b, hcsv_h, hcsv_b = horizon_table(rows, hcis, hdiffs)
    time_h, time_b = timing_table(rows)
    _write_csv(os.path.join(out_dir, "mae.csv"), csv_h, csv_b)
    _write_csv(os.path.join(out_dir, "differences.csv"), dcsv_h, dcsv_b)
    _write_csv(os.path.join(out_dir, "mae_by_horizon.csv"), hcsv_h, hcsv_b)
    _write_csv(os.path.join(out_dir, "timing.csv"), time_h, time_b)
    evals = [(r.model, r.ev) for r in rows]
    curves = [(r.model, r.meta["history"]) for r in rows if r.meta.get("history")]
    figs = []
    if curves:
        figures.learning_curves(curves, os.path.join(out_dir, "learning_curves.png"))
        figs.append(("learning curves", "learning_curves.png"))
    figures.pred_vs_true(evals, os.path.join(out_dir, "pred_vs_true.png"))
    figures.mae_by_horizon(evals, os.path.join(out_dir, "mae_by_horizon.png"), hcis)
    figs += [
        ("predicted against true", "pred_vs_true.png"),
        ("MAE by horizon", "mae_by_horizon.png"),
    ]
    shown = _time_plot_model(rows, cis)
    if shown is not None:
        figures.time_plot(shown.model, shown.ev, os.path.join(out_dir, "time_plot.png"))
        figs.append((f"time plot ({shown.model})", "time_plot.png"))
    targets = rows[0].ev.target_names
    curve_lines = _learning_curve_files(registry, rows, store, out_dir)
    if curve_lines:
        figs.append(
            ("learning curve: test MAE x against training segments", LEARNING_CURVE + ".png")
        )
    versions = {r.model: r.entry.version for r in rows}
    loop_lines = closed_loop.section(versions, rows[0].meta, dataset_id, registry, store,
                                     simulations, out_dir)  # fmt: skip

    lines = ["# drivecast: the paper's table, rerun", ""]
    if quick_note(rows):
        lines += [quick_note(rows), ""]
    lines += [
        f"Dataset {dataset_id} (recipe {rows[0].meta.get('recipe')}; targets "
        f"{', '.join(figures.axis_label(t, k) for k, t in enumerate(targets))}). **The data "
        "differ**: the paper's figures come from the Waymo Open Dataset v1 (32 training tars, "
        "8 validation tars as test); ours from the store these models were trained on, so the "
        "columns are not comparable one to one.",
        "",
        "## Test MAE (m/s²)",
        "",
        "Mean absolute error over every test window and predicted frame, with its 95 % "
        "segment-bootstrap interval (2,000 resamples of the test segments). `persist` holds "
        "the last observed acceleration for all 5 future frames; `zero` predicts 0.",
        "",
        *_table(md_h, md_b),
        "",
        "## Differences to persistence and to lstm_12 (m/s²)",
        "",
        "Paired on the windows both models predicted; negative means lower error than the "
        "reference. Intervals: 95 % segment bootstrap.",
        "",
        *_table(dmd_h, dmd_b),
        "",
        "## MAE x by horizon (m/s²)",
        "",
        f"Test MAE of {figures.axis_label(targets[0], 0)} at each predicted frame (horizon h "
        f"frames, h × {NOMINAL_DT_S:g} s, after the last observed one) with its 95 % "
        "segment-bootstrap interval; below, each model's paired difference to persist at "
        "that horizon (negative: lower error than persist). Also in mae_by_horizon.csv.",
        "",
        *_table(hmd_h, hmd_b),
        "",
        *(_table(hdmd_h, hdmd_b) + [""] if hdmd_b else []),
        "Against persistence by horizon, an order stated only where the interval of the paired "
        "difference excludes zero:",
        "",
        *horizon_orderings(rows, hdiffs),
        "",
        "## Orderings",
        "",
        *orderings(rows, diffs),
        "",
        *curve_lines,
        *idm_section(rows),
        *loop_lines,
        "## Training time",
        "",
        "Seconds of wall time per model and what they are made of: data prep (the join of the "
        "dataset with embeddings or images, paid by the first model of each kind of input), "
        "embedding (vectors missing from the store's cache, computed once), the fit (in the "
        "epochs, and outside them: set-up, restoring the best weights, tree and IDM fits), the "
        "test evaluation and the registration. `other` is whatever the parts leave of the "
        "wall time, so each row adds up. The first torch model and the first tree model of a "
        "process also pay their library's lazy imports, in `fit outside epochs` (torch's "
        "optimiser imports torch._dynamo: seconds on a busy CPU).",
        "",
        *_table(time_h, time_b),
        "",
    ]
    ds_s = {r.meta.get("timing", {}).get("dataset_seconds") for r in rows} - {None}
    if ds_s:
        lines += [
            "Before the models, each session built (or found) the dataset once: "
            + ", ".join(f"{s:.1f} s" for s in sorted(ds_s))
            + ".",
            "",
        ]
    by = {r.model: r.meta.get("timing", {}) for r in rows}
    spe = {m: by.get(m, {}).get("seconds_per_epoch") for m in ("lstm_12", "lstm_all")}
    if spe["lstm_12"] and spe["lstm_all"]:
        lines += [
            f"lstm_all / lstm_12 per epoch: {spe['lstm_all'] / spe['lstm_12']:.2f}x "
            "(the paper: 21x).",
            "",
        ]
    lines += ["## Figures", "", "Each also as PDF beside the PNG.", ""]
    lines += [f"![{title}]({f})" + "\n" for title, f in figs]
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path


def _learning_curve_files(
    registry: Registry, rows: list[Row], store: str | None, out_dir: str
) -> list[str]:
    """Write learning_curve.png, .pdf and .csv when models of the report's recipe are on two
    datasets or more, and return the report's section; an earlier report's files are removed
    otherwise, and the section is [] (or one line when datasets were left out)."""
    for ext in (".png", ".pdf", ".csv"):
        stale = os.path.join(out_dir, LEARNING_CURVE + ext)
        if os.path.exists(stale):
            os.remove(stale)
    recipe_id = rows[0].meta.get("recipe_id")
    points, left_out = learning_curve(registry, recipe_id, store) if recipe_id else ([], [])
    found = len({p.dataset_id for p in points})
    recipe = f"{rows[0].meta.get('recipe')} ({recipe_id})"
    if found < 2:
        if found + len(left_out) < 2:
            return []
        return [
            "## Learning curve",
            "",
            f"Not drawn: models of recipe {recipe} are on {found + len(left_out)} datasets, but "
            f"the manifests of {', '.join(left_out)} are not found (a store moved or deleted), "
            "so fewer than two have a count of training segments.",
            "",
        ]
    target = figures.axis_label(rows[0].ev.target_names[0], 0)
    curves = [(m, [(p.train_segments, p.mae_x) for p in points if p.model == m])
              for m in MODELS if any(p.model == m for p in points)]  # fmt: skip
    figures.learning_curve(curves, os.path.join(out_dir, LEARNING_CURVE + ".png"), target)
    header = ["dataset", "train segments", "test segments", "model", "version", "quick",
              "MAE x", "MAE x low", "MAE x high"]  # fmt: skip
    body = [[p.dataset_id, p.train_segments, p.test_segments, p.model, p.version, p.quick,
             *_csv_cells([p.mae_x])] for p in points]  # fmt: skip
    _write_csv(os.path.join(out_dir, LEARNING_CURVE + ".csv"), header, body)
    return learning_curve_section(points, left_out, recipe, target)


# The IDM's parameters in IDMParams order with their units (training/idm.py).
_IDM_UNITS = {"a_max": "m/s²", "v0": "m/s", "time_headway": "s", "s0": "m", "b": "m/s²",
              "delta": ""}  # fmt: skip


def idm_section(rows: list[Row]) -> list[str]:
    """The IDM's fitted parameters, the fit chosen on validation and its validation MAE against
    zero's, over all windows and those with a front car ([] without an IDM row)."""
    row = next((r for r in rows if r.model == "idm"), None)
    report = (row.meta.get("idm") or {}) if row else {}
    if "params" not in report:
        return []
    at_bound = set(report.get("at_bound") or [])
    params = ", ".join(
        f"{n} {report['params'][n]:.3g}{' ' + u if u else ''}"
        + (" (at its bound)" if n in at_bound else "")
        for n, u in _IDM_UNITS.items()
        if n in report["params"]
    )
    fit = report.get("fit", "linear/all/first")
    tried = report.get("fit_search") or []
    chosen = (f" (the lowest validation MAE of {len(tried)} fits; each one's: `drivecast models "
              "show idm`)") if tried else ""  # fmt: skip
    lines = ["## The IDM's fit", "", f"Fit `{fit}`{chosen}; parameters: {params}.", ""]
    if "val_mae" in report:
        v, f = report["val_mae"], report["val_mae_front"]
        lines += [
            f"Validation MAE (m/s², all targets): idm {_fmt(v['idm'])}, zero {_fmt(v['zero'])} "
            f"over all {report['val_windows']} windows; idm {_fmt(f['idm'])}, zero "
            f"{_fmt(f['zero'])} over the {report['val_front_windows']} with a front car at the "
            "last observed frame (the IDM sees no lights or queues beyond the labels).",
            "",
        ]
    return lines


def _time_plot_model(rows: list[Row], cis: dict[str, list[Interval]]) -> Row | None:
    """The learned model with the lowest mean MAE over the targets (the time plot's)."""
    learned = [r for r in rows if r.learned and len(r.ev.pred)]
    if not learned:
        return None
    return min(learned, key=lambda r: np.mean([c.value for c in cis[r.model]]))
