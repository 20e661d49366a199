"""Evaluation: predictions with their window keys, metrics, and the store's ``predictions`` table.

``Evaluation`` is one model version's predictions on one dataset's test windows: ``pred`` and
``true`` (W, P, K) in m/s^2, and each window's keys (``segment``, and ``timestamp_micros`` /
``frame_index`` of its last observed frame), so predictions of two models join window by window
and the segment bootstrap (training/uncertainty.py) knows each window's segment.

``metrics(pred, true)`` averages over every window and every predicted frame:
``mae_x = mean |pred[..., 0] - true[..., 0]|`` (the paper's "MAE of x acceleration"),
``rmse_x = sqrt(mean (pred - true)^2)``, likewise y and z (the paper recipe's third target);
``mae_by_step_<axis>`` is the MAE per predicted frame (horizon 1..P).

``write_predictions(store, ev)`` writes the evaluation as rows of the ``predictions`` table
(feature_store/schema.py), one file per model version and dataset, atomically, so
``drivecast sql "SELECT ... FROM predictions"`` sees every evaluated version.

``check_disjoint`` is the guard every evaluation runs: the test windows' segments must share
nothing with the segments the model was trained or early-stopped on.
"""

from __future__ import annotations

import io
import os
import time
import uuid
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from feature_store import fsio
from feature_store.fsio import read_json, write_json
from training.registry import METRICS, PREDICTIONS

AXES = ("x", "y", "z")
LOCK_WAIT_S = 60.0  # how long a predictions write waits for an ETL holding the store


def metrics(pred: np.ndarray, true: np.ndarray) -> dict[str, float | int | list[float]]:
    """MAE / RMSE per component of (W, P, K) predictions against truth (m/s^2)."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    if pred.shape != true.shape or pred.ndim != 3:
        raise ValueError(f"pred {pred.shape} and true {true.shape} must be equal (W, P, K)")
    err = pred - true  # (W, P, K)
    out: dict[str, float | int | list[float]] = {"n_windows": int(len(err))}
    for k, axis in enumerate(AXES[: err.shape[2]]):
        e = err[..., k]
        out[f"mae_{axis}"] = float(np.abs(e).mean()) if e.size else float("nan")
        out[f"rmse_{axis}"] = float(np.sqrt((e**2).mean())) if e.size else float("nan")
        out[f"mae_by_step_{axis}"] = np.abs(e).mean(axis=0).tolist() if e.size else []
    return out


def check_disjoint(test_segments: Iterable[str], seen_segments: Iterable[str]) -> None:
    """ValueError when a test segment is also a training or validation segment."""
    shared = sorted(set(test_segments) & set(seen_segments))
    if shared:
        raise ValueError(f"test windows come from training segments: {shared[:5]}")


@dataclass
class Evaluation:
    """Predictions of model ``model`` ``version`` on ``dataset_id``'s test windows."""

    model: str
    version: str
    dataset_id: str
    target_names: list[str]
    pred: np.ndarray  # (W, P, K) float32, m/s^2
    true: np.ndarray  # (W, P, K) float32, m/s^2
    segment: np.ndarray  # (W,) str
    timestamp_micros: np.ndarray  # (W,) int64, the last observed frame
    frame_index: np.ndarray  # (W,) int32, the last observed frame

    def __post_init__(self) -> None:
        w = len(self.pred)
        if self.pred.shape != self.true.shape or self.pred.ndim != 3:
            raise ValueError(f"pred {self.pred.shape} and true {self.true.shape} must be (W, P, K)")
        if not len(self.segment) == len(self.timestamp_micros) == len(self.frame_index) == w:
            raise ValueError("one key per window: segment, timestamp_micros, frame_index")
        if self.pred.shape[2] != len(self.target_names):
            raise ValueError(f"{self.pred.shape[2]} targets, names {self.target_names}")

    def metrics(self) -> dict:
        return metrics(self.pred, self.true) | {
            "dataset_id": self.dataset_id,
            "n_segments": int(len(set(self.segment.tolist()))),
            "target_names": list(self.target_names),
        }

    def window_errors(self) -> np.ndarray:
        """(W, K) each window's MAE over its predicted frames, per target (m/s^2)."""
        return np.abs(self.pred.astype(np.float64) - self.true).mean(axis=1)

    def horizon_errors(self, target: int = 0) -> np.ndarray:
        """(W, P) each window's absolute error at each predicted frame (horizon 1..P) of target
        ``target`` (m/s^2); its mean over the windows is ``metrics``' ``mae_by_step``."""
        return np.abs(self.pred[..., target].astype(np.float64) - self.true[..., target])

    def save(self, folder: str) -> None:
        """``predictions.npz`` (arrays and keys) and ``metrics.json`` into ``folder``, each
        written to a temporary file and renamed (a reader never sees half a file); a folder on
        object storage (a registry there) gets each in one upload, which is as whole."""
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            pred=self.pred,
            true=self.true,
            segment=self.segment.astype(str),
            timestamp_micros=self.timestamp_micros.astype(np.int64),
            frame_index=self.frame_index.astype(np.int32),
            target_names=np.asarray(self.target_names, str),
            model=np.asarray(self.model),
            version=np.asarray(self.version),
            dataset_id=np.asarray(self.dataset_id),
        )
        if fsio.is_remote(folder):
            fsio.write_bytes(fsio.join(folder, PREDICTIONS), buf.getvalue())
            write_json(fsio.join(folder, METRICS), self.metrics())
            return
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, PREDICTIONS)
        tmp = f"{path}.tmp-{uuid.uuid4().hex}"
        try:
            with open(tmp, "wb") as f:
                f.write(buf.getvalue())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise
        write_json(os.path.join(folder, METRICS), self.metrics())

    @classmethod
    def load(cls, folder: str, version: str | None = None) -> Evaluation:
        """Read what ``save`` wrote; ``version`` overrides the stored one (an evaluation saved
        into a draft before its version number was known)."""
        path = fsio.join(folder, PREDICTIONS)
        with fsio.open_file(path) as f, np.load(io.BytesIO(f.read())) as z:
            if "segment" not in z:
                raise ValueError(
                    f"{path} has no window keys (written by an older drivecast): "
                    "run drivecast evaluate --model NAME:VERSION"
                )
            return cls(
                model=str(z["model"]),
                version=version or str(z["version"]),
                dataset_id=str(z["dataset_id"]),
                target_names=z["target_names"].tolist(),
                pred=z["pred"],
                true=z["true"],
                segment=z["segment"].astype(object),
                timestamp_micros=z["timestamp_micros"],
                frame_index=z["frame_index"],
            )

    def table(self) -> pa.Table:
        """The rows of the ``predictions`` table: window × horizon × target."""
        w, p, k = self.pred.shape
        shape = (w, p, k)
        grid = {
            "segment": np.broadcast_to(self.segment.astype(object)[:, None, None], shape),
            "timestamp_micros": np.broadcast_to(self.timestamp_micros[:, None, None], shape),
            "frame_index": np.broadcast_to(self.frame_index[:, None, None], shape),
            "horizon": np.broadcast_to(np.arange(1, p + 1, dtype=np.int32)[None, :, None], shape),
            "target": np.broadcast_to(np.asarray(self.target_names, object)[None, None, :], shape),
        }
        n = w * p * k
        cols = {name: pa.array(a.reshape(-1)) for name, a in grid.items()}
        return pa.table(
            {
                "dataset_id": pa.array([self.dataset_id] * n, pa.string()),
                "model": pa.array([self.model] * n, pa.string()),
                "version": pa.array([self.version] * n, pa.string()),
                **cols,
                "predicted": pa.array(self.pred.reshape(-1).astype(np.float64)),
                "actual": pa.array(self.true.reshape(-1).astype(np.float64)),
            }
        )


def load_evaluation(entry, dataset_id: str | None = None) -> Evaluation:
    """The stored evaluation of a registry Entry on ``dataset_id`` (default: its own)."""
    folder = entry.evaluation_dir(dataset_id)
    if not fsio.exists(fsio.join(folder, PREDICTIONS)):
        raise FileNotFoundError(
            f"{entry.ref} has no evaluation on {dataset_id or 'its dataset'}: "
            f"run drivecast evaluate --model {entry.ref}"
        )
    return Evaluation.load(folder, entry.version)


def stored_metrics(entry, dataset_id: str | None = None) -> dict:
    """The metrics.json of ``entry``'s evaluation on ``dataset_id`` (default: its own)."""
    return read_json(fsio.join(entry.evaluation_dir(dataset_id), METRICS))


def write_predictions(store: str, ev: Evaluation) -> str:
    """Write ``ev`` as the ``predictions`` file of its model version and dataset (replacing an
    earlier evaluation of the same version on the same dataset); returns the path. Waits up to
    ``LOCK_WAIT_S`` for an ETL that holds the store."""
    from feature_store import schema
    from feature_store import store as fstore

    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            with fstore.store_lock(store):
                parts = {"dataset_id": ev.dataset_id, "model": ev.model}
                meta = {"model": ev.model, "version": ev.version, "dataset_id": ev.dataset_id}
                return fstore.write_table(
                    store, schema.PREDICTIONS, ev.version, ev.table(), parts, meta
                )
        except fstore.StoreBusy:
            if time.monotonic() > deadline:
                raise fstore.StoreBusy(
                    f"{store} stayed locked by another writer for {LOCK_WAIT_S:.0f} s; the "
                    f"model is registered: write its predictions later with drivecast evaluate "
                    f"--model {ev.model}:{ev.version}"
                ) from None
            time.sleep(0.5)
