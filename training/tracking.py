"""Experiment tracking: every ``drivecast train`` and ``drivecast retrain`` as an MLflow run.

drivecast's registry (training/registry.py) and the ``runs`` table stay the record that every
verb reads; ML engineers look at experiments in MLflow, so a tracked verb writes a copy there.
The one home of everything MLflow: no other module imports ``mlflow``.

**When.** ``tracking`` (``--tracking none|mlflow`` on ``train``, ``retrain``, ``schedule`` and
``models promote``; the config key ``tracking``) says it. Unset, it is ``mlflow`` when
``MLFLOW_TRACKING_URI`` is set and ``none`` otherwise, so a user who did neither sees no
change. ``mlflow`` without the ``[mlflow]`` extra installed is the user's mistake (one line,
exit 2, nothing trained); the environment variable alone without the extra is a warning and no
tracking (the variable may be set for another tool: without the extra nothing changes).

**Where.** ``MLFLOW_TRACKING_URI`` (and ``MLFLOW_REGISTRY_URI``, MLflow's own default to it);
unset, a file store ``mlruns/`` beside the registry folder (``data/models`` → ``data/mlruns``).
A file store, not SQLite, because MLflow's SQLite store needs ``alembic``, which
mlflow-skinny does not install; MLflow 3.18 keeps the file store in maintenance mode and opens
it only with ``MLFLOW_ALLOW_FILE_STORE=true``, which ``open_tracking`` sets for a file URI
(a reader of that store sets it too: ``MLFLOW_ALLOW_FILE_STORE=true python -c ...``). The
experiment is ``MLFLOW_EXPERIMENT_NAME``, default ``drivecast``.

**What.** One run per verb (run name: the verb, or the cycle's run id), tagged
``drivecast.verb``, ``dataset_id``, ``code_version`` and the command line, with the verb's
config as params and, when a report was written, the report folder (its figures, tables and
``report.md``) as artifacts under ``report/``. Nested in it, one run per model version trained
(run name ``NAME:VERSION``): params the resolved TrainingConfig the version recorded (its
``meta.json`` ``options``) and the form it kept; metrics the test MAE of each target with its
95 % segment-bootstrap interval (``test_mae_<target>``, ``..._low``, ``..._high``; the rule of
training/uncertainty.py), the same at each horizon (``test_mae_<target>_by_horizon``, step =
horizon 1..P), and for torch models ``train_loss`` and ``val_loss`` per epoch (step = epoch,
1-based); tags ``dataset_id``, ``code_version``, ``drivecast.model``, ``drivecast.version``.

**Model versions.** Each version is registered in MLflow's model registry under its drivecast
name with the same number (drivecast ``v0003`` is MLflow version 3; source: the version's
folder, tag ``drivecast.version``). MLflow numbers versions itself, so a drivecast version
whose predecessors MLflow lacks (trained before tracking was on) first has them registered,
tagged ``drivecast.backfilled``; where MLflow is already past that number (another registry
shares the tracking URI) the version is not registered and a warning says so. After every
tracked verb the ``champion`` alias in MLflow is set to the version drivecast's alias names,
and removed from any other model's, so MLflow shows the one champion drivecast serves.

A failure of MLflow after the verb's own work is done raises ``TrackingFailed``: the verb's
outputs stand (the message says so), the exit status says tracking failed.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlparse

from drivecast.errors import UsageError
from feature_store.fsio import is_remote

if TYPE_CHECKING:  # the registry (numpy, pydantic) is imported when tracking is on, not for
    # --help: every tracking verb's parser calls tracking_flag
    from training.registry import Entry, Registry

log = logging.getLogger("drivecast.tracking")

MODES = ("none", "mlflow")
URI_ENV = "MLFLOW_TRACKING_URI"
EXPERIMENT_ENV, DEFAULT_EXPERIMENT = "MLFLOW_EXPERIMENT_NAME", "drivecast"
ALLOW_FILE_STORE_ENV = "MLFLOW_ALLOW_FILE_STORE"
DEFAULT_DIR = "mlruns"  # beside the registry folder
EXTRA = "pip install 'drivecast[mlflow]'"
# Tags of drivecast's own (the MLflow UI groups tags by prefix).
VERB, MODEL, VERSION, BACKFILLED = (
    "drivecast.verb", "drivecast.model", "drivecast.version", "drivecast.backfilled",
)  # fmt: skip
# log_batch's limits per call (MLflow's REST API refuses more; tags go in create_run).
_MAX_METRICS, _MAX_PARAMS = 1000, 100


class TrackingFailed(RuntimeError):
    """MLflow failed after the verb's own work was done (the message says what stands)."""


def tracking_flag(parser) -> None:
    """``--tracking``, the same flag on every verb that tracks (its key: ``tracking``)."""
    parser.add_argument(
        "--tracking", default=None, choices=MODES,
        help=f"log the run to MLflow (needs the [mlflow] extra) or not (default: mlflow when "
        f"{URI_ENV} is set, else none)",
    )  # fmt: skip


def resolve_mode(mode: str | None) -> str:
    """``mode`` as given, or (None) ``mlflow`` when MLFLOW_TRACKING_URI is set, else ``none``."""
    if mode is not None:
        return mode
    return "mlflow" if os.environ.get(URI_ENV) else "none"


def default_uri(models_dir: str) -> str:
    """The file store beside the registry folder: ``<parent of models_dir>/mlruns``."""
    parent = Path(os.path.abspath(models_dir)).parent
    return (parent / DEFAULT_DIR).as_uri()


def open_tracking(mode: str | None, models_dir: str) -> MlflowTracking | None:
    """The tracking of a verb that writes to ``models_dir``, or None when it is off (module
    docstring, "When"). UsageError when ``mlflow`` is asked for and the extra is not installed,
    or when the tracking store cannot be opened; called before the verb's work, so a mistake
    costs nothing."""
    chosen = resolve_mode(mode)
    if chosen == "none":
        return None
    try:
        import mlflow  # noqa: F401 (the extra's presence)
    except ImportError:
        if mode is None:
            log.warning(f"{URI_ENV} is set but MLflow is not installed ({EXTRA}): not tracked")
            return None
        raise UsageError(f"tracking mlflow needs the mlflow extra: {EXTRA}") from None
    if not os.environ.get(URI_ENV) and is_remote(models_dir):
        raise UsageError(f"--tracking mlflow with a registry at {models_dir} needs {URI_ENV} "
                         "(a tracking server): the default file store sits beside a local "
                         "registry")  # fmt: skip
    uri = os.environ.get(URI_ENV) or default_uri(models_dir)
    if urlparse(uri).scheme in ("", "file"):
        os.environ.setdefault(ALLOW_FILE_STORE_ENV, "true")  # see the module docstring
    from training.registry import Registry

    try:
        return MlflowTracking(uri, Registry(models_dir))
    except Exception as exc:  # noqa: BLE001 (any store MLflow cannot open: one line)
        raise UsageError(f"tracking mlflow: cannot open {uri}: {_short(exc)}") from None


class MlflowTracking:
    """An MLflow client on one tracking URI and experiment, for one drivecast registry."""

    def __init__(self, uri: str, registry: Registry) -> None:
        from mlflow import MlflowClient

        self.uri, self.registry = uri, registry
        self.client = MlflowClient(tracking_uri=uri, registry_uri=os.environ.get(
            "MLFLOW_REGISTRY_URI", uri))  # fmt: skip
        name = os.environ.get(EXPERIMENT_ENV) or DEFAULT_EXPERIMENT
        found = self.client.get_experiment_by_name(name)
        self.experiment_id = found.experiment_id if found else self.client.create_experiment(name)

    # ------------------------------------------------------------------------------- runs

    def log_verb(
        self, verb: str, params: Mapping[str, Any], tags: Mapping[str, Any],
        entries: Iterable[Entry] = (), metrics: Mapping[str, float | None] | None = None,
        report_dir: str | None = None, run_name: str | None = None, failed: bool = False,
    ) -> str:  # fmt: skip
        """Log one verb's run, a nested run per newly tracked version of ``entries`` (each
        registered: ``register``), ``report_dir`` as artifacts; then ``sync_champion``.
        Returns the run id; TrackingFailed when MLflow fails."""
        t0 = time.perf_counter()
        try:
            run = self.client.create_run(self.experiment_id, run_name=run_name or verb,
                                         tags={VERB: verb} | _strings(tags))  # fmt: skip
            run_id = run.info.run_id
            self._batch(run_id, params=params, metrics=metrics or {})
            n = 0
            for entry in entries:
                n += self._log_version(run_id, verb, entry)
            if report_dir:
                self.client.log_artifacts(run_id, report_dir, "report")
            self.client.set_terminated(run_id, "FAILED" if failed else "FINISHED")
            self._sync_champion()
        except Exception as exc:  # noqa: BLE001 (MLflow's errors are many kinds)
            raise TrackingFailed(f"MLflow tracking at {self.uri} failed: {_short(exc)}") from exc
        log.info(f"tracked in MLflow ({self.uri}): run {run_id}, {n} model versions, "
                 f"{time.perf_counter() - t0:.2f} s")  # fmt: skip
        return run_id

    def _log_version(self, parent_id: str, verb: str, entry: Entry) -> int:
        """A nested run for ``entry`` and its registration; 0 (nothing logged) when MLflow
        holds that version already (a reused challenger, a rerun), else 1."""
        if self._registered(entry) is not None:
            return 0
        meta = entry.meta()
        tags = {"mlflow.parentRunId": parent_id, VERB: verb, MODEL: entry.name,
                VERSION: entry.version, "dataset_id": meta.get("dataset_id"),
                "code_version": meta.get("code_version")}  # fmt: skip
        run = self.client.create_run(self.experiment_id, run_name=entry.ref, tags=_strings(tags))
        chosen = {f"chosen_{k}": meta[k] for k in ("target_form", "loss") if k in meta}
        params = dict(meta.get("options", {})) | {"kind": meta.get("kind")} | chosen
        self._batch(run.info.run_id, params=params, metrics={}, steps=version_metrics(entry))
        self.client.set_terminated(run.info.run_id)
        self.register(entry, run.info.run_id)
        return 1

    def _batch(
        self, run_id: str, params: Mapping[str, Any], metrics: Mapping[str, float | None],
        steps: Iterable[tuple[str, float, int]] = (),
    ) -> None:  # fmt: skip
        """Params and metrics (``metrics`` at step 0, ``steps`` at theirs), in as many
        ``log_batch`` calls as MLflow's limits need."""
        from mlflow.entities import Metric, Param

        now = int(time.time() * 1000)
        ms = [Metric(k, float(v), now, 0) for k, v in metrics.items() if v is not None]
        ms += [Metric(k, float(v), now, step) for k, v, step in steps]
        ps = [Param(k, _param(v)) for k, v in params.items()]
        for i in range(0, len(ps), _MAX_PARAMS):
            self.client.log_batch(run_id, params=ps[i : i + _MAX_PARAMS])
        for i in range(0, len(ms), _MAX_METRICS):
            self.client.log_batch(run_id, metrics=ms[i : i + _MAX_METRICS])

    # ---------------------------------------------------------------------- model registry

    def _versions(self, name: str) -> dict[int, Any]:
        """MLflow's versions of registered model ``name`` by number ({} when not registered)."""
        found = self.client.search_model_versions(f"name='{name}'")
        return {int(v.version): v for v in found}

    def _registered(self, entry: Entry):
        """MLflow's version of ``entry`` (same name and number, tagged as it), or None."""
        v = self._versions(entry.name).get(_number(entry.version))
        return v if v is not None and v.tags.get(VERSION) == entry.version else None

    def register(self, entry: Entry, run_id: str | None = None) -> bool:
        """Register ``entry`` as MLflow version N of its name (drivecast ``vN``), any missing
        predecessors first (module docstring, "Model versions"); False, with a warning, when
        MLflow cannot give it that number."""
        from mlflow.exceptions import MlflowException

        try:
            tags = {"drivecast.registry": self.registry.root}
            self.client.create_registered_model(entry.name, tags=tags)
        except MlflowException as exc:
            if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                raise
        have, n = self._versions(entry.name), _number(entry.version)
        if n in have and have[n].tags.get(VERSION) == entry.version:
            return True
        if max(have, default=0) >= n:
            log.warning(
                f"{entry.ref} not registered in MLflow: its {entry.name} is at version "
                f"{max(have)} already (does another registry share {self.uri}?)"
            )
            return False
        for k in range(max(have, default=0) + 1, n + 1):
            version = f"v{k:04d}"
            tags = {VERSION: version} | ({} if k == n else {BACKFILLED: "true"})
            created = self.client.create_model_version(
                entry.name, source=self._source(entry.name, version),
                run_id=run_id if k == n else None, tags=tags,
            )  # fmt: skip
            if int(created.version) != k:  # another writer registered one meanwhile
                log.warning(f"{entry.name}:{version} became MLflow version {created.version}")
                return False
        return True

    def _source(self, name: str, version: str) -> str:
        return Path(os.path.join(self.registry.root, name, version)).absolute().as_uri()

    def sync_champion(self) -> None:
        """MLflow's ``champion`` alias where drivecast's names it, and on no other model
        (after ``models promote``); TrackingFailed when MLflow fails."""
        try:
            self._sync_champion()
        except Exception as exc:  # noqa: BLE001 (MLflow's errors are many kinds)
            raise TrackingFailed(f"MLflow tracking at {self.uri} failed: {_short(exc)}") from exc

    def _sync_champion(self) -> None:
        from mlflow.exceptions import MlflowException

        from training.registry import CHAMPION

        current = self.registry.alias(CHAMPION)
        for name in self.registry.names():
            try:
                aliases = self.client.get_registered_model(name).aliases
            except MlflowException as exc:
                if exc.error_code == "RESOURCE_DOES_NOT_EXIST":
                    continue
                raise
            at = aliases.get(CHAMPION)
            if at is not None and (current is None or (name, int(at)) !=
                                   (current.name, _number(current.version))):  # fmt: skip
                self.client.delete_registered_model_alias(name, CHAMPION)
        if current is not None and self.register(current):
            self.client.set_registered_model_alias(
                current.name, CHAMPION, str(_number(current.version))
            )


def version_metrics(entry: Entry) -> list[tuple[str, float, int]]:
    """``(key, value, step)`` of a version's metrics (module docstring, "What"): its test
    evaluation's MAE per target and per horizon with 95 % segment-bootstrap intervals, and the
    per-epoch losses its ``meta.json`` history holds (none for a model with no epochs)."""
    from training.evaluate import load_evaluation
    from training.uncertainty import segment_bootstrap

    out: list[tuple[str, float, int]] = []
    try:
        ev = load_evaluation(entry)
    except FileNotFoundError:
        ev = None
    if ev is not None and len(ev.pred):
        cis = segment_bootstrap(ev.window_errors(), ev.segment)
        for target, ci in zip(ev.target_names, cis, strict=True):
            out += _interval(f"test_mae_{target}", ci, 0)
        for k, target in enumerate(ev.target_names):
            for h, ci in enumerate(segment_bootstrap(ev.horizon_errors(k), ev.segment), 1):
                out += _interval(f"test_mae_{target}_by_horizon", ci, h)
        out += [("test_windows", float(len(ev.pred)), 0),
                ("test_segments", float(len(set(ev.segment.tolist()))), 0)]  # fmt: skip
    history = entry.meta().get("history") or {}
    for key in ("train_loss", "val_loss"):
        out += [(key, float(v), e) for e, v in enumerate(history.get(key) or [], 1)
                if v is not None]  # fmt: skip
    return out


def _interval(key: str, ci, step: int) -> list[tuple[str, float, int]]:
    return [(key, ci.value, step), (f"{key}_low", ci.low, step), (f"{key}_high", ci.high, step)]


def _number(version: str) -> int:
    """drivecast's ``v0003`` → MLflow's 3."""
    return int(version.removeprefix("v"))


def _param(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


def _strings(tags: Mapping[str, Any]) -> dict[str, str]:
    return {k: _param(v) for k, v in tags.items() if v is not None}


def _short(exc: BaseException) -> str:
    """An exception as one line (MLflow's messages run to paragraphs)."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:300]}{'...' if len(text) > 300 else ''}"
