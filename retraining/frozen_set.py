"""The frozen benchmark: the test segments every champion and challenger is compared on.

Scores of two cycles compare only when they are measured on the same windows, so the first
cycle records which test segments the benchmark is, and every later cycle scores on exactly
those, however many test segments have arrived since. The record lives in the registry
(``Registry.benchmark_record``: ``<models>/_benchmark/benchmark.json``)::

    {"recipe": "corrected", "recipe_id": "...", "segments": [...], "made_at": "...",
     "made_by": "<run id>", "dataset_id": "...", "history": [earlier records]}

When first made it is the champion's test segments (what it was judged on) or, with no
champion, the test segments of the cycle's dataset. Test segments that arrive later are scored
and reported apart (``split``) and join only with ``--rebase-benchmark``, which makes every
test segment of the cycle's dataset the benchmark and keeps the old record in ``history``.
Windows are selected by segment, so the benchmark's windows are the same in every dataset
of the recipe (a dataset's test split keeps a test segment's windows as they were).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from feature_store.fsio import utc_now
from training.evaluate import Evaluation


@dataclass(frozen=True)
class Benchmark:
    """The benchmark's segments and where they came from (module docstring)."""

    recipe: str
    recipe_id: str
    segments: tuple[str, ...]
    made_at: str
    made_by: str
    dataset_id: str
    history: tuple[dict[str, Any], ...] = field(default=())

    def record(self) -> dict[str, Any]:
        return {"recipe": self.recipe, "recipe_id": self.recipe_id,
                "segments": list(self.segments), "made_at": self.made_at,
                "made_by": self.made_by, "dataset_id": self.dataset_id,
                "history": list(self.history)}  # fmt: skip

    @classmethod
    def from_record(cls, rec: dict[str, Any]) -> Benchmark:
        return cls(rec["recipe"], rec["recipe_id"], tuple(rec["segments"]), rec["made_at"],
                   rec["made_by"], rec["dataset_id"], tuple(rec.get("history", ())))  # fmt: skip


def make(segments, dataset, run_id: str, previous: Benchmark | None = None) -> Benchmark:
    """A benchmark of ``segments`` for ``dataset``'s recipe, made by run ``run_id``; a previous
    benchmark goes into its history."""
    history = () if previous is None else (*previous.history, previous.record() | {"history": []})
    return Benchmark(dataset.recipe.name, dataset.recipe.recipe_id, tuple(sorted(set(segments))),
                     utc_now(), run_id, dataset.dataset_id, history)  # fmt: skip


def dataset_test_segments(dataset) -> list[str]:
    """The test segments of a built dataset (those with test windows)."""
    return sorted(set(dataset.window_keys("test")["segment"].tolist()))


def subset(ev: Evaluation, mask: np.ndarray) -> Evaluation:
    """The windows of ``ev`` where ``mask`` (W,) is true."""
    return Evaluation(ev.model, ev.version, ev.dataset_id, ev.target_names, ev.pred[mask],
                      ev.true[mask], ev.segment[mask], ev.timestamp_micros[mask],
                      ev.frame_index[mask])  # fmt: skip


def split(ev: Evaluation, bench: Benchmark) -> tuple[Evaluation, Evaluation]:
    """``(on the benchmark's segments, on the other test segments)`` of an evaluation."""
    on = np.isin(ev.segment.astype(str), np.asarray(bench.segments, dtype=str))
    return subset(ev, on), subset(ev, ~on)


def pooled(ev: Evaluation) -> Evaluation:
    """``ev`` with its targets pooled into one: a window's error is then its MAE over every
    target and horizon (the gate's one number per window), so the segment bootstrap of its
    mean is the interval of the MAE averaged over targets."""
    w, p, k = ev.pred.shape
    return Evaluation(ev.model, ev.version, ev.dataset_id, ["mean"], ev.pred.reshape(w, p * k, 1),
                      ev.true.reshape(w, p * k, 1), ev.segment, ev.timestamp_micros,
                      ev.frame_index)  # fmt: skip
