"""The dataset builder: a recipe over the store's ``frames`` → windows of (inputs, targets).

All per-frame work happens in DuckDB, in one query over the ``frames`` view:

- each input and target is smoothed with ``AVG(col) OVER (PARTITION BY segment, run_index
  ORDER BY frame_index ROWS BETWEEN p PRECEDING AND f FOLLOWING)``, centred (p = f) or
  trailing (f = 0), the same numbers as feature_store.smoothing's numpy functions, shrinking
  windows at a run's ends included;
- each frame's position in its run and the run's length give, in SQL, whether a window of
  ``past + future`` frames starts there (every ``stride``-th frame of a run, and the window
  fits inside the run). Partitioning by (segment, run_index) means no window and no average
  crosses a segment boundary or a time break (feature_store.kinematics).

The ordered per-frame matrix is fetched once (Arrow → numpy) and windows are gathered with
fancy indexing, ``X[starts[:, None] + arange(past)]``: no Python loop over rows. Every valid
window is taken once (stride 1 by default): consecutive windows overlap, as is standard, and
none is duplicated (the authors' sampling with replacement is not copied).

Output under ``<out_dir>/<dataset_id>/`` (``out_dir`` defaults to ``<store>/datasets``)::

    manifest.json          recipe (full definition), parameters, store files read, counts
    frame_keys.parquet     one row per frame fetched: segment, timestamp_micros, frame_index,
                           split (the store's), run_index, dataset_split
    <split>/x.npy          (W, past, F) float32 inputs          split in train, val, test
    <split>/y.npy          (W, future, K) float32 targets
    <split>/rows.npy       (W, past + future) int64 rows of frame_keys.parquet of each window

so a trainer joins embeddings or images by (segment, timestamp_micros) of a window's rows.
The folder is written under a temporary name and renamed into place, so a reader never sees a
half-written dataset. ``dataset_id`` hashes the resolved recipe, the builder version and the
frames files read (path relative to the store, size, mtime): the same store and recipe give
the same id, and a build whose manifest exists is skipped unless ``force``.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from drivecast import __version__
from feature_store import catalog, fsio, store
from feature_store.recipes import DATASET_SPLITS, Recipe, Smoothing, assign_splits, get_recipe
from feature_store.schema import FRAMES

# Bumped whenever the builder's output for the same recipe and store would change.
BUILDER_VERSION = 2  # 2: val topped up to floor(0.2 n) training segments
DATASETS = "datasets"
MANIFEST = "manifest.json"
FRAME_KEYS = "frame_keys.parquet"
ARRAYS = ("x", "y", "rows")
_ASSIGN = "_dataset_split_assignment"
_SNAPSHOT = "_dataset_frames"
log = logging.getLogger("drivecast.dataset")


class NoWindows(ValueError):
    """A recipe that yields no window over the store; the message says why."""


def _ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _frame_clause(s: Smoothing) -> str:
    before = f"{s.preceding} PRECEDING" if s.preceding else "CURRENT ROW"
    after = f"{s.following} FOLLOWING" if s.following else "CURRENT ROW"
    return f"ROWS BETWEEN {before} AND {after}"


def smoothed_sql(column: str, smoothing: Smoothing) -> str:
    """The SQL of ``column`` smoothed inside its run (a DOUBLE; booleans count as 0 / 1)."""
    return (
        f"AVG(CAST({_ident(column)} AS DOUBLE)) OVER (PARTITION BY segment, run_index "
        f"ORDER BY frame_index {_frame_clause(smoothing)})"
    )


@dataclass(frozen=True)
class _Plan:
    """The matrix query of a recipe: SQL, and which result columns are x's and y's."""

    sql: str
    x_columns: tuple[str, ...]
    y_columns: tuple[str, ...]


def source_columns(recipe: Recipe) -> list[str]:
    """The frames columns a build of ``recipe`` reads: keys, run, inputs and targets."""
    keys = ["segment", "timestamp_micros", "frame_index", "split", "run_index"]
    return keys + list(dict.fromkeys(recipe.input_names + recipe.targets))


def plan(recipe: Recipe, source: str = "frames", assignment: str = _ASSIGN) -> _Plan:
    """The one query that gives every assigned frame, ordered, with smoothed inputs, targets
    and a ``window_start`` flag. ``source`` names a relation with ``source_columns(recipe)``
    (the frames view, or a snapshot of it), ``assignment`` one of (segment, split_code)."""
    aliases: dict[tuple[str, Smoothing], str] = {}  # the same average is computed once

    def alias(column: str, smoothing: Smoothing) -> str:
        key = (column, smoothing)
        if key not in aliases:
            aliases[key] = f"_c{len(aliases)}"
        return aliases[key]

    x_cols = tuple(alias(c, recipe.smoothing) for c in recipe.input_names)
    y_cols = tuple(alias(c, recipe.target_smoothing) for c in recipe.targets)
    smoothed = ",\n           ".join(
        f"{smoothed_sql(c, s)} AS {a}" for (c, s), a in aliases.items()
    )
    span = recipe.past + recipe.future
    sql = f"""
WITH src AS (
    SELECT f.*, a.split_code
    FROM {_ident(source)} AS f JOIN {_ident(assignment)} AS a USING (segment)
), smoothed AS (
    SELECT split_code, segment, timestamp_micros, frame_index, split, run_index,
           {smoothed},
           ROW_NUMBER() OVER (PARTITION BY segment, run_index ORDER BY frame_index) - 1
               AS position_in_run,
           COUNT(*) OVER (PARTITION BY segment, run_index) AS run_length
    FROM src
)
SELECT *,
       (position_in_run % {recipe.stride} = 0
        AND position_in_run + {span} <= run_length) AS window_start
FROM smoothed
ORDER BY split_code, segment, run_index, frame_index
"""
    return _Plan(sql, x_cols, y_cols)


# ---------------------------------------------------------------------------------- identity


def store_files(store_dir: str) -> list[dict[str, Any]]:
    """The frames files a build reads: path relative to the store, size (bytes), mtime (ns)."""
    out = []
    for path in store.table_files(store_dir, FRAMES):
        size, mtime_ns = fsio.stat(path)
        out.append({"path": fsio.relpath(path, store_dir), "size": size, "mtime_ns": mtime_ns})
    return out


def dataset_id(recipe: Recipe, files: list[dict[str, Any]]) -> str:
    """``<recipe name>-<hash>`` of the resolved recipe, the builder version and ``files``."""
    payload = {
        "builder_version": BUILDER_VERSION,
        "recipe": recipe.definition(),
        "files": files,
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return f"{recipe.name}-{hashlib.sha256(text.encode()).hexdigest()[:16]}"


def default_out_dir(store_dir: str) -> str:
    """Where datasets of ``store_dir`` go unless told otherwise: ``<store>/datasets``."""
    return fsio.join(store_dir, DATASETS)


# ---------------------------------------------------------------------------------- datasets


@dataclass
class BuiltDataset:
    """A built dataset on disk: its manifest and (lazily loaded) arrays.

    ``numpy(split)`` → ``(x, y)``: x ``(W, past, F)`` float32 inputs (``feature_names``),
    y ``(W, future, K)`` float32 targets (``target_names``). ``rows(split)`` ``(W, past +
    future)`` int64: each window's rows of ``frame_keys()``. ``reused``: read from disk (a
    build that found its dataset already there, or ``load_dataset``), not built by this call.
    """

    path: str
    manifest: dict[str, Any]
    reused: bool = False
    _arrays: dict[tuple[str, str], np.ndarray] = field(default_factory=dict, repr=False)
    _keys: pa.Table | None = field(default=None, repr=False)

    @property
    def dataset_id(self) -> str:
        return self.manifest["dataset_id"]

    @property
    def recipe(self) -> Recipe:
        """The recipe exactly as it was built (from the manifest's definition)."""
        return Recipe.from_definition(self.manifest["recipe"]["definition"])

    @property
    def feature_names(self) -> list[str]:
        return list(self.manifest["feature_names"])

    @property
    def target_names(self) -> list[str]:
        return list(self.manifest["target_names"])

    @property
    def counts(self) -> dict[str, int]:
        """Windows per split."""
        return {s: c["windows"] for s, c in self.manifest["counts"].items()}

    @property
    def segment_counts(self) -> dict[str, int]:
        """Segments assigned to each split (``train`` without the validation ones)."""
        return {s: c["segments"] for s, c in self.manifest["counts"].items()}

    def _array(self, split: str, name: str) -> np.ndarray:
        if split not in DATASET_SPLITS:
            raise KeyError(f"no split {split!r}; splits are {DATASET_SPLITS}")
        key = (split, name)
        if key not in self._arrays:
            path = fsio.join(self.path, split, f"{name}.npy")
            if fsio.is_remote(path):
                self._arrays[key] = np.load(io.BytesIO(fsio.read_bytes(path)))
            else:
                self._arrays[key] = np.load(path)
        return self._arrays[key]

    def numpy(self, split: str) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` of ``split``: ``(W, past, F)`` and ``(W, future, K)`` float32."""
        return self._array(split, "x"), self._array(split, "y")

    def torch(self, split: str) -> tuple[Any, Any]:
        """``(x, y)`` of ``split`` as torch tensors sharing the numpy arrays' memory."""
        import torch

        x, y = self.numpy(split)
        return torch.from_numpy(x), torch.from_numpy(y)

    def rows(self, split: str) -> np.ndarray:
        """``(W, past + future)`` int64: each window's frames as rows of ``frame_keys()``."""
        return self._array(split, "rows")

    def frame_keys(self) -> pa.Table:
        """One row per frame: segment, timestamp_micros, frame_index, split, run_index,
        dataset_split."""
        if self._keys is None:
            self._keys = fsio.read_table(fsio.join(self.path, FRAME_KEYS))
        return self._keys

    def split_segments(self, split: str) -> list[str]:
        """The segments whose frames the dataset assigned to ``split`` (one of
        ``DATASET_SPLITS``: ``train`` without the validation ones), sorted."""
        if split not in DATASET_SPLITS:
            raise KeyError(f"no split {split!r}; splits are {DATASET_SPLITS}")
        keys = self.frame_keys()
        pairs = zip(keys.column("segment").to_pylist(),
                    keys.column("dataset_split").to_pylist(), strict=True)  # fmt: skip
        return sorted({s for s, d in pairs if d == split})

    def window_keys(self, split: str) -> dict[str, np.ndarray]:
        """Each window's keys: ``segment`` ``(W,)`` and ``timestamp_micros``, ``frame_index``
        ``(W, past + future)`` (the first ``past`` columns are the observed frames)."""
        keys, rows = self.frame_keys(), self.rows(split)
        seg = keys.column("segment").to_numpy(zero_copy_only=False)
        ts = keys.column("timestamp_micros").to_numpy()
        fi = keys.column("frame_index").to_numpy()
        return {"segment": seg[rows[:, 0]], "timestamp_micros": ts[rows], "frame_index": fi[rows]}


def _segment_splits(con: Any, source: str) -> dict[str, str]:
    """Each segment's store split; ValueError when a segment sits under two splits, or when
    a frame lacks its run or position (a window could then cross a time break)."""
    src = _ident(source)
    missing = con.sql(
        f"SELECT list(DISTINCT segment ORDER BY segment) FROM {src} "
        "WHERE run_index IS NULL OR frame_index IS NULL OR split IS NULL"
    ).fetchall()[0][0]
    if missing:
        raise ValueError(f"frames without run_index, frame_index or split in segments {missing}")
    rows = con.sql(
        f"SELECT segment, list(DISTINCT split ORDER BY split) FROM {src} GROUP BY segment"
    ).fetchall()
    mixed = {seg: splits for seg, splits in rows if len(splits) != 1}
    if mixed:
        raise ValueError(f"segments under more than one split in the store: {mixed}")
    return {seg: splits[0] for seg, splits in rows}


def _windows(
    starts: np.ndarray, past: int, future: int, xm: np.ndarray, ym: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gather windows from the per-frame matrices: rows (W, past + future), x, y."""
    rows = starts[:, None] + np.arange(past + future, dtype=np.int64)  # (W, past + future)
    return xm[rows[:, :past]], ym[rows[:, past:]], rows


def _matrix(table: pa.Table, columns: tuple[str, ...]) -> np.ndarray:
    """``(N, len(columns))`` float32 from result columns (one conversion per column)."""
    out = np.empty((table.num_rows, len(columns)), dtype=np.float32)
    for j, name in enumerate(columns):
        out[:, j] = table.column(name).to_numpy()
    return out


def _finite_windows(
    x: np.ndarray, y: np.ndarray, rows: np.ndarray, segments: np.ndarray, names: list[str]
) -> tuple[np.ndarray, dict[str, dict[str, Any]]]:
    """Which windows hold only finite inputs and targets ``(W,)``, and for each segment with a
    window that does not: how many windows it loses and in which columns (x's then y's)."""
    bad_x = ~np.isfinite(x).all(axis=1)  # (W, F)
    bad_y = ~np.isfinite(y).all(axis=1)  # (W, K)
    bad = np.concatenate([bad_x, bad_y], axis=1)  # (W, F + K)
    ok = ~bad.any(axis=1)
    dropped: dict[str, dict[str, Any]] = {}
    for w in np.flatnonzero(~ok):
        entry = dropped.setdefault(str(segments[rows[w, 0]]), {"windows": 0, "columns": set()})
        entry["windows"] += 1
        entry["columns"].update(n for n, b in zip(names, bad[w], strict=True) if b)
    for entry in dropped.values():
        entry["columns"] = sorted(entry["columns"])
    return ok, dropped


def build_dataset(
    store_dir: str,
    recipe: Recipe | str,
    past: int | None = None,
    future: int | None = None,
    stride: int | None = None,
    out_dir: str | None = None,
    force: bool = False,
) -> BuiltDataset:
    """Build (or find already built) the windows of ``recipe`` over the store's frames.

    ``past``, ``future``, ``stride`` default to the recipe's (10, 5, 1). ``out_dir`` holds
    dataset folders (default ``<store>/datasets``). A window holding a non-finite value (NaN,
    inf, or NULL in the store) is left out, never filled: the manifest's
    ``non_finite_windows`` names each such segment with its count and columns, and a warning is
    logged. Raises ValueError when a segment sits under two store splits, ``NoWindows`` (a
    ValueError) naming why when the recipe yields no window at all, RuntimeError when the
    frames files change while the build reads them.
    """
    base = get_recipe(recipe) if isinstance(recipe, str) else recipe
    rec = base.with_params(past, future, stride)
    out_dir = out_dir or default_out_dir(store_dir)
    files = store_files(store_dir)
    did = dataset_id(rec, files)
    final = fsio.join(out_dir, did)
    if not force and fsio.exists(fsio.join(final, MANIFEST)):
        return load_dataset(final)

    p = plan(rec, _SNAPSHOT)
    with catalog.connect(store_dir) as con:
        # One read of the files for both queries below (each file opened once).
        cols = ", ".join(_ident(c) for c in source_columns(rec))
        snapshot = f"CREATE TEMP TABLE {_ident(_SNAPSHOT)} AS SELECT {cols} FROM frames;"
        con.execute(snapshot)
        seg_splits = _segment_splits(con, _SNAPSHOT)
        assigned = assign_splits(seg_splits, rec)
        code = {s: i for i, s in enumerate(DATASET_SPLITS)}
        segs = sorted(assigned)
        con.register(
            _ASSIGN,
            pa.table(
                {
                    "segment": pa.array(segs, pa.string()),
                    "split_code": pa.array([code[assigned[s]] for s in segs], pa.int8()),
                }
            ),
        )
        table = con.sql(p.sql).to_arrow_table()
    if store_files(store_dir) != files:
        raise RuntimeError(f"frames files in {store_dir!r} changed during the build; rebuild")

    xm, ym = _matrix(table, p.x_columns), _matrix(table, p.y_columns)
    split_code = table.column("split_code").to_numpy()
    starts_all = np.flatnonzero(table.column("window_start").to_numpy(zero_copy_only=False))
    feature_names, target_names = list(rec.input_names), list(rec.targets)
    arrays: dict[tuple[str, str], np.ndarray] = {}
    counts: dict[str, dict[str, int]] = {}
    segment_of_row = table.column("segment").to_numpy(zero_copy_only=False)
    non_finite: dict[str, dict[str, Any]] = {}
    for split, k in code.items():
        starts = starts_all[split_code[starts_all] == k]
        x, y, rows = _windows(starts, rec.past, rec.future, xm, ym)
        # A NaN or infinity (a NULL in the store) costs only the windows holding it, named by
        # segment in the manifest; nothing is filled in, and no segment stops the build.
        ok, dropped = _finite_windows(x, y, rows, segment_of_row, feature_names + target_names)
        x, y, rows = x[ok], y[ok], rows[ok]
        non_finite.update(dropped)
        arrays[(split, "x")], arrays[(split, "y")], arrays[(split, "rows")] = x, y, rows
        counts[split] = {
            "windows": int(len(rows)),
            "non_finite_windows": int(np.count_nonzero(~ok)),
            "segments": sum(1 for s in assigned.values() if s == split),
            "frames": int(np.count_nonzero(split_code == k)),
        }
    if not any(c["windows"] for c in counts.values()):
        raise NoWindows(_why_no_window(rec, table, len(starts_all)))
    for seg, entry in sorted(non_finite.items()):
        log.warning(
            "segment %s: %d windows left out, non-finite (NaN, inf or NULL) values in %s",
            seg, entry["windows"], ", ".join(entry["columns"]),
        )  # fmt: skip

    dataset_split = pa.array(np.array(DATASET_SPLITS, dtype=object)[split_code], pa.string())
    keys = pa.table(
        {
            "segment": table.column("segment"),
            "timestamp_micros": table.column("timestamp_micros"),
            "frame_index": table.column("frame_index"),
            "split": table.column("split"),
            "run_index": table.column("run_index"),
            "dataset_split": dataset_split,
        }
    )
    manifest = {
        "dataset_id": did,
        "recipe": {
            "name": rec.name,
            "version": rec.version,
            "recipe_id": rec.recipe_id,
            "causal": rec.causal,
            "definition": rec.definition(),
        },
        "params": {"past": rec.past, "future": rec.future, "stride": rec.stride},
        "feature_names": feature_names,
        "target_names": target_names,
        "split_codes": code,
        "counts": counts,
        "excluded_segments": sorted(set(seg_splits) - set(assigned)),
        "non_finite_windows": non_finite,
        "store": fsio.canonical(store_dir),
        "store_files": files,
        "sql": snapshot + "\n" + p.sql.strip(),
        "arrays": {
            s: {a: {"path": f"{s}/{a}.npy", "shape": list(arrays[(s, a)].shape)} for a in ARRAYS}
            for s in DATASET_SPLITS
        },
        "frame_keys": FRAME_KEYS,
        "builder_version": BUILDER_VERSION,
        "drivecast_version": __version__,
        "created_at": fsio.utc_now(),
    }
    _write(final, manifest, arrays, keys, force)
    return BuiltDataset(final, manifest, reused=False, _arrays=arrays, _keys=keys)


def _why_no_window(rec: Recipe, table: pa.Table, starts: int) -> str:
    """Why ``rec`` yields no window over the frames of ``table`` (the builder's query result):
    no frames, runs shorter than a window, or every window non-finite."""
    what = f"recipe {rec.name!r} with past {rec.past}, future {rec.future} yields no window"
    if table.num_rows == 0:
        return f"{what}: the store has no frames of a segment the recipe's splits take"
    if starts == 0:
        runs = table.group_by(["segment", "run_index"]).aggregate([("frame_index", "count")])
        lengths = runs.column("frame_index_count").to_numpy()
        i = int(np.argmax(lengths))
        return (
            f"{what}: a window is {rec.past + rec.future} consecutive frames of one run, and "
            f"the longest run in the store has {int(lengths[i])} frames (segment "
            f"{runs.column('segment')[i].as_py()}); ask for fewer frames (--past, --future)"
        )
    return f"{what}: each of its {starts} windows holds a non-finite value (NaN, inf or NULL)"


def _dataset_files(
    manifest: dict[str, Any], arrays: dict[tuple[str, str], np.ndarray], keys: pa.Table
) -> list[tuple[tuple[str, ...], Callable[[BinaryIO], Any]]]:
    """(path parts inside the dataset folder, a function writing the file to a binary stream)
    of each file of a dataset, the manifest last: a folder with a manifest is a dataset."""
    files: list[tuple[tuple[str, ...], Callable[[BinaryIO], Any]]] = [
        ((split, f"{a}.npy"), functools.partial(np.save, arr=arrays[(split, a)]))
        for split in DATASET_SPLITS
        for a in ARRAYS
    ]
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    files.append(((FRAME_KEYS,), lambda f: pq.write_table(keys, f, compression=store.COMPRESSION)))
    files.append(((MANIFEST,), lambda f: f.write(text.encode())))
    return files


def _write(
    final: str,
    manifest: dict[str, Any],
    arrays: dict[tuple[str, str], np.ndarray],
    keys: pa.Table,
    force: bool,
) -> None:
    """Write the dataset folder under a temporary name, then rename it into place (on object
    storage: each file one upload, the manifest, which makes it a dataset, last)."""
    files = _dataset_files(manifest, arrays, keys)
    if fsio.is_remote(final):
        if not force and fsio.exists(fsio.join(final, MANIFEST)):
            return  # another build of the same id finished first: same content
        for parts, write in files:
            buf = io.BytesIO()
            write(buf)
            fsio.write_bytes(fsio.join(final, *parts), buf.getvalue())
        return
    parent = os.path.dirname(final)
    os.makedirs(parent, exist_ok=True)
    # Hidden, so list_datasets never sees a folder still being written.
    tmp = os.path.join(parent, f".{os.path.basename(final)}{store.TMP_MARK}{uuid.uuid4().hex}")
    try:
        for parts, write in files:
            path = os.path.join(tmp, *parts)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "wb") as f:
                write(f)
        old = None
        if os.path.exists(final):
            if not force and os.path.exists(os.path.join(final, MANIFEST)):
                shutil.rmtree(tmp)  # another build of the same id finished first: same content
                return
            old = f"{tmp}-old"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_dataset(
    path_or_id: str, store_dir: str | None = None, out_dir: str | None = None
) -> BuiltDataset:
    """A built dataset from its folder, or from its id under ``out_dir`` (default
    ``<store>/datasets``). FileNotFoundError when there is none."""
    path = path_or_id
    if not fsio.isfile(fsio.join(path, MANIFEST)):
        parent = out_dir or (default_out_dir(store_dir) if store_dir else None)
        if parent is None:
            raise FileNotFoundError(f"no dataset at {path_or_id!r} (give store_dir for an id)")
        path = fsio.join(parent, path_or_id)
    manifest_path = fsio.join(path, MANIFEST)
    if not fsio.isfile(manifest_path):
        raise FileNotFoundError(f"no dataset manifest at {manifest_path!r}")
    manifest = json.loads(fsio.read_bytes(manifest_path))
    return BuiltDataset(path, manifest, reused=True)


# ------------------------------------------------------------------- naming a dataset later


def dataset_record(ds: BuiltDataset, store_dir: str) -> dict[str, str]:
    """What a user of ``ds`` (a registered model's ``meta.json``) records to find it again,
    however the store is named then (another working directory, a symbolic link, a move):
    ``dataset_id``, ``store`` (its canonical name: fsio.canonical) and ``dataset_dir`` (the
    dataset's folder relative to the store; its canonical name when it lies outside)."""
    return {
        "dataset_id": ds.dataset_id,
        "store": fsio.canonical(store_dir),
        "dataset_dir": fsio.store_relative(ds.path, store_dir),
    }


def find_dataset(
    record: dict[str, Any], store_dir: str, out_dir: str | None = None
) -> BuiltDataset:
    """The dataset a ``dataset_record`` names: its folder in ``store_dir`` as named now, then
    in the store it recorded, then its id under ``out_dir`` (default ``<store>/datasets``).
    A record of older code has ``dataset_path`` instead (relative to the working directory of
    the run that wrote it), tried first. FileNotFoundError when there is none."""
    if "dataset_dir" in record:
        tries = [fsio.in_store(record["dataset_dir"], s) for s in (store_dir, record["store"])]
    else:
        tries = [record["dataset_path"]] if record.get("dataset_path") else []
    for path in dict.fromkeys(tries):
        if fsio.isfile(fsio.join(path, MANIFEST)):
            ds = load_dataset(path)
            if ds.dataset_id == record["dataset_id"]:
                return ds
    return load_dataset(record["dataset_id"], store_dir, out_dir)


def of_store(record: dict[str, Any], store_dir: str) -> bool:
    """Whether the dataset a ``dataset_record`` names is one of ``store_dir``'s: it was built
    from that store (the canonical names compared, so any name of the store will do), or the
    store holds a dataset of its id (a store moved or copied since; or a record of older code
    whose ``dataset_path`` is relative to another working directory)."""
    built_from = record.get("store") or _manifest_store(record.get("dataset_path"))
    if built_from is not None and fsio.canonical(built_from) == fsio.canonical(store_dir):
        return True
    inside = [fsio.join(default_out_dir(store_dir), record["dataset_id"])]
    where = record.get("dataset_dir")
    if where and not (fsio.is_remote(where) or os.path.isabs(where)):
        inside.append(fsio.in_store(where, store_dir))
    return any(fsio.isfile(fsio.join(p, MANIFEST)) for p in dict.fromkeys(inside))


def _manifest_store(path: str | None) -> str | None:
    """The store a dataset folder's manifest names (None when there is no manifest there)."""
    try:
        return json.loads(fsio.read_bytes(fsio.join(path, MANIFEST)))["store"] if path else None
    except (OSError, KeyError, ValueError):
        return None


def list_datasets(store_dir: str, out_dir: str | None = None) -> list[BuiltDataset]:
    """Every built dataset under ``out_dir`` (default ``<store>/datasets``), oldest first."""
    parent = out_dir or default_out_dir(store_dir)
    found = [
        load_dataset(fsio.join(parent, name))
        for name in sorted(fsio.listdir(parent))
        if not name.startswith(".") and fsio.isfile(fsio.join(parent, name, MANIFEST))
    ]
    return sorted(found, key=lambda d: (d.manifest["created_at"], d.dataset_id))
