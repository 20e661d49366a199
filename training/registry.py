"""The model registry: ``<root>/<model>/<version>/`` folders, one per trained model, and aliases.

Each version folder holds::

    checkpoint.pt     self-describing (training/checkpoint.py): arch, recipe, features,
                      normalisation statistics fitted on the training split, provenance
    meta.json         model, version, created_at, dataset id, store and folder (relative to
                      the store: feature_store.datasets.dataset_record), recipe, features,
                      targets, embedding model id, code version, options, timings, history
    metrics.json      test-split metrics on its own dataset (training/evaluate.py)
    predictions.npz   those test predictions and truth (W, P, K) with each window's keys
    evaluations/<dataset id>/   the same two files for an evaluation on another dataset

**Nothing is ever visible half-registered.** A version is written into a hidden staging folder
``<root>/<model>/.staging-<uuid>`` (``Registry.draft``) and renamed to ``vNNNN`` last, under a
per-model lock, so a reader (``versions``, the server, the retraining cycle) sees a complete
folder or none, and a killed trainer leaves only a staging folder that no listing shows.

**On object storage** (``root`` = ``s3://bucket/prefix``, or ``gs://`` through the same fsspec
code in feature_store/fsio.py) there is no rename and no lock, so the same promise is kept with
conditional writes. The draft is a local temporary folder; ``commit`` claims the next number by
creating ``<model>/vNNNN.claim`` only if absent (``If-None-Match: *``: two trainers never share a
number), uploads the files under ``<model>/vNNNN/`` and writes the marker
``<model>/vNNNN.committed`` last. Readers list only versions with a marker, so a half-uploaded
version (a trainer killed mid-upload) is invisible, its number skipped; the next trainer to
draft removes its files once its claim is a day old (the claim stays: the number is never
reused). A checkpoint is read
through a local copy in the user's cache (``Entry.checkpoint``), keyed by the object's ETag.

**The frozen benchmark** of the retraining cycle (retraining/frozen_set.py) is kept beside the
aliases, in ``<root>/_benchmark/benchmark.json`` (``benchmark_record``, ``set_benchmark``),
replaced atomically in the same way: the test segments every champion and challenger is
compared on, fixed when first made, so scores compare across cycles.

**Aliases** (``champion``) are JSON files ``<root>/_aliases/<alias>.json`` naming a model and a
version, replaced atomically (written to a temporary file, then renamed over the old one; on
object storage one upload), so a reader sees the old champion or the new one, never a torn file.
A promotion is a compare-and-swap: it writes only if the alias is still the one it read (locally
checked under a lock; on object storage ``If-Match`` its ETag, or ``If-None-Match`` when unset),
so of two promoters racing one wins and the other gets ``AliasMoved``, never a silent
overwrite of a promotion it did not see. ``promote`` sets one,
``alias`` reads it, ``resolve`` turns ``NAME``, ``NAME:VERSION`` or ``champion`` into an Entry.
``parse_ref`` is the one reading of such a reference: every verb that names a model calls it
(through ``resolve``, or ``model_name`` for the verbs that train a new version).

``root`` defaults to ``data/models`` under the working directory; ``registry_location`` is the
check of a ``--models`` flag or a config's field (one line for an unknown scheme, a missing
bucket, refused credentials: ``fsio.bucket_problem``).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator

from drivecast.version import code_version
from feature_store import fsio
from feature_store.fsio import is_remote, join, json_bytes, local, read_json, utc_now, write_json

DEFAULT_ROOT = os.path.join("data", "models")
CHECKPOINT, META, METRICS = "checkpoint.pt", "meta.json", "metrics.json"
PREDICTIONS = "predictions.npz"
EVALUATIONS = "evaluations"
ALIASES = "_aliases"
BENCHMARK_DIR, BENCHMARK = "_benchmark", "benchmark.json"
CHAMPION = "champion"
TRAINING_CODE = "training"  # the package whose source a model's code_version hashes
_STAGING = ".staging-"
# On object storage, beside each vNNNN/ prefix: its number taken, and (last) its files complete.
_CLAIM, _MARKER = ".claim", ".committed"
_VERSION = re.compile(r"^v(\d{4,})$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# A draft lives seconds, an upload minutes; one a day old is a killed trainer's (a local staging
# folder, or on object storage a claim with no marker: _clean_abandoned).
_STALE_STAGING_S = 24 * 3600.0


class AliasMoved(RuntimeError):
    """A promotion that lost a race: the alias changed between reading it and replacing it."""


class NotRegistered(LookupError):
    """A model reference that names no registered version (the message says which)."""

    def __str__(self) -> str:  # LookupError's str() would quote the message
        return str(self.args[0]) if self.args else ""


def registry_root(root: str) -> str:
    """``root`` as the registry names it: a local folder (``file://`` dropped) or an
    object-storage URL (``s3://bucket/prefix``) less a trailing ``/``, never taken for a local
    folder named ``s3:``."""
    return fsio.canonical(root) if is_remote(root) else local(root)


def registry_location(root: str) -> str:
    """``registry_root(root)``, checked where it is named (``--models``, a config's
    ``models_dir``): ValueError with one line when a URL cannot be reached as named (an unknown
    scheme or a missing filesystem package, a bucket that does not exist, refused credentials),
    before anything is trained or written."""
    root = registry_root(root)
    problem = fsio.bucket_problem(root, flag="--models", what="the model registry")
    if problem:
        raise ValueError(problem)
    return root


def registry_problem(root: str) -> str | None:
    """One line saying why no registry is at ``root`` (for a verb that reads one), or None: every
    such verb says it in these words."""
    if not (fsio.listdir(root) if is_remote(root) else os.path.isdir(root)):
        return f"no model registry at {root} (make one with drivecast train)"
    return None


# A config's registry field: registry_location checks it as the config is read.
RegistryRoot = Annotated[str, AfterValidator(registry_location)]


def normalise_version(version: str) -> str:
    """``3``, ``v3`` or ``v0003`` → ``v0003``; ValueError for anything else."""
    m = re.fullmatch(r"v?(\d+)", version.strip())
    if not m:
        raise ValueError(f"version {version!r} is not v<number> (e.g. v0003)")
    return f"v{int(m.group(1)):04d}"


class BadReference(ValueError):
    """Text that is not ``NAME``, ``NAME:VERSION`` or ``champion``; ``reason`` says why."""

    def __init__(self, text: str, reason: str) -> None:
        super().__init__(f"{text!r} is not NAME, NAME:VERSION or {CHAMPION}: {reason}")
        self.text, self.reason = text, reason


@dataclass(frozen=True)
class ModelRef:
    """A parsed model reference: ``name`` with a normalised ``version`` (``v0003``) or None
    (the newest version, or an alias such as ``champion``, which takes no version)."""

    name: str
    version: str | None = None

    @property
    def champion(self) -> bool:
        return self.name == CHAMPION and self.version is None

    def __str__(self) -> str:
        return f"{self.name}:{self.version}" if self.version else self.name


def parse_ref(text: str) -> ModelRef:
    """``NAME``, ``NAME:VERSION`` (``v0003``, ``v3`` or ``3``) or ``champion`` → ModelRef: the
    one reading of a model reference, for every verb that names a model. BadReference for a
    malformed one, before any registry is looked at."""
    name, sep, version = text.strip().partition(":")
    if not name:
        raise BadReference(text, "no model name")
    if sep and not version.strip():
        raise BadReference(text, "no version after ':'")
    if name == CHAMPION and sep:
        raise BadReference(text, f"the {CHAMPION} alias takes no version")
    try:
        return ModelRef(name, normalise_version(version) if sep else None)
    except ValueError as exc:
        raise BadReference(text, str(exc)) from None


def trained_ref(text: str) -> ModelRef:
    """A model named to be trained (``train --model``, the cycle's challengers): ``NAME`` or
    an alias, read by ``parse_ref``; ValueError for a version (training makes a new one, it
    does not pick one)."""
    r = parse_ref(text)
    if r.version is not None:
        raise ValueError(
            f"{text.strip()!r}: training makes a new version; name the model ({r.name}), "
            "not a version"
        )
    return r


@dataclass(frozen=True)
class Entry:
    """One registered model version (or, before ``commit``, a draft of one)."""

    name: str
    version: str
    path: str

    @property
    def ref(self) -> str:
        """``NAME:VERSION``, the form ``Registry.resolve`` reads back."""
        return f"{self.name}:{self.version}"

    @property
    def checkpoint(self) -> str:
        """A local path of the checkpoint (``torch.load`` reads files): the file itself, or, for
        a version on object storage, its copy in the user's cache (downloaded once, keyed by
        the object's ETag)."""
        if is_remote(self.path):
            return fsio.cached_copy(join(self.path, CHECKPOINT), fsio.cache_root("models"))
        return os.path.join(self.path, CHECKPOINT)

    def meta(self) -> dict[str, Any]:
        return read_json(join(self.path, META))

    def metrics(self) -> dict[str, Any]:
        """Test metrics on the model's own dataset; FileNotFoundError when not evaluated."""
        return read_json(join(self.path, METRICS))

    def evaluation_dir(self, dataset_id: str | None = None) -> str:
        """Where the evaluation on ``dataset_id`` lives (None or its own dataset: the top)."""
        if dataset_id is None or dataset_id == self.meta().get("dataset_id"):
            return self.path
        return join(self.path, EVALUATIONS, dataset_id)

    def evaluated_datasets(self) -> list[str]:
        """Dataset ids this version has been evaluated on, its own first."""
        evaluated = fsio.exists(join(self.path, METRICS))
        own = [self.meta()["dataset_id"]] if evaluated else []
        return own + sorted(fsio.listdir(join(self.path, EVALUATIONS)))

    def predictions(self) -> tuple[np.ndarray, np.ndarray]:
        """``(pred, true)`` on its own dataset's test split, (W, P, K) each, m/s^2."""
        with fsio.open_file(join(self.path, PREDICTIONS)) as f, np.load(f) as z:
            return z["pred"], z["true"]


class Registry:
    """Model versions and aliases under ``root`` (see the module docstring)."""

    def __init__(self, root: str = DEFAULT_ROOT) -> None:
        self.root = registry_root(root)
        self.remote = is_remote(self.root)

    # ------------------------------------------------------------------------ registering

    @contextlib.contextmanager
    def draft(self, name: str) -> Iterator[Entry]:
        """A staging folder for a new version of ``name``: write its files into ``draft.path``
        inside the ``with`` and end with ``commit(draft, meta)``; on an exception (or without a
        commit) the staging folder is removed, and no listing ever showed it::

            with registry.draft("lstm_12") as d:
                save_checkpoint(d.checkpoint, model, ...)
                entry = registry.commit(d, meta)
        """
        if not _NAME.match(name) or name.startswith("_"):
            raise ValueError(f"model name {name!r} must be letters, digits, '_', '.', '-'")
        if self.remote:  # written locally, uploaded by commit
            self._clean_abandoned(name)
            staging = tempfile.mkdtemp(prefix=f"drivecast-{name}-")
            try:
                yield Entry(name, "", staging)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
            return
        base = os.path.join(self.root, name)
        os.makedirs(base, exist_ok=True)
        self._clean_staging(base)
        staging = os.path.join(base, f"{_STAGING}{uuid.uuid4().hex}")
        os.mkdir(staging)
        try:
            yield Entry(name, "", staging)
        finally:
            shutil.rmtree(staging, ignore_errors=True)  # gone already when committed

    def commit(self, draft: Entry, meta: dict[str, Any]) -> Entry:
        """Write ``meta.json`` into ``draft`` and rename it to the next version (on object
        storage: claim the number, upload, write the marker); return it."""
        if self.remote:
            return self._commit_remote(draft, meta)
        base = os.path.dirname(draft.path)
        with _locked(os.path.join(base, ".lock")):
            n = max((int(_VERSION.match(v).group(1)) for v in self._version_dirs(draft.name)),
                    default=0) + 1  # fmt: skip
            version = f"v{n:04d}"
            full = {"model": draft.name, "version": version, "created_at": utc_now(),
                    "code_version": code_version(TRAINING_CODE)} | meta  # fmt: skip
            write_json(os.path.join(draft.path, META), full)
            final = os.path.join(base, version)
            os.rename(draft.path, final)  # under the lock: final cannot exist
        return Entry(draft.name, version, final)

    def _commit_remote(self, draft: Entry, meta: dict[str, Any]) -> Entry:
        base = join(self.root, draft.name)
        n = max((int(_VERSION.match(v).group(1)) for v in self._numbers(draft.name)),
                default=0) + 1  # fmt: skip
        while True:  # the claim is the lock: created only if absent, so no number is shared
            version = f"v{n:04d}"
            try:
                fsio.write_bytes(join(base, version + _CLAIM),
                                 json_bytes({"claimed_at": utc_now()}), exclusive=True)  # fmt: skip
                break
            except FileExistsError:
                n += 1
        full = {"model": draft.name, "version": version, "created_at": utc_now(),
                "code_version": code_version(TRAINING_CODE)} | meta  # fmt: skip
        write_json(os.path.join(draft.path, META), full)
        final = join(base, version)
        for d, _, files in os.walk(draft.path):
            for f in files:
                rel = os.path.relpath(os.path.join(d, f), draft.path).replace(os.sep, "/")
                fsio.upload(os.path.join(d, f), join(final, *rel.split("/")))
        fsio.write_bytes(join(base, version + _MARKER), json_bytes({"committed_at": utc_now()}))
        return Entry(draft.name, version, final)

    def _clean_staging(self, base: str) -> None:
        now = time.time()
        for d in os.listdir(base):
            if not d.startswith(_STAGING):
                continue
            path = os.path.join(base, d)
            try:
                stale = now - os.path.getmtime(path) > _STALE_STAGING_S
            except FileNotFoundError:  # another trainer committed (renamed) it meanwhile
                continue
            if stale:
                shutil.rmtree(path, ignore_errors=True)

    def _clean_abandoned(self, name: str) -> None:
        """On object storage, the staging folder's counterpart: the files of a version claimed
        over ``_STALE_STAGING_S`` ago and never marked (its trainer was killed mid-upload) are
        removed. Its claim stays, so the number is never claimed again and no live trainer's
        upload can lie under that prefix; a version whose upload takes longer than that loses
        its files."""
        base = join(self.root, name)
        names = set(fsio.listdir(base))
        for claim in sorted(n for n in names if n.endswith(_CLAIM)):
            version = claim[: -len(_CLAIM)]
            if not _VERSION.match(version) or version + _MARKER in names:
                continue
            try:
                _, claimed_ns = fsio.stat(join(base, claim))  # the server's clock
            except FileNotFoundError:
                continue
            if time.time_ns() - claimed_ns <= _STALE_STAGING_S * 1e9:
                continue
            for f in fsio.find(join(base, version)):
                with contextlib.suppress(FileNotFoundError):
                    fsio.remove(f)

    # --------------------------------------------------------------------------- reading

    def _version_dirs(self, name: str) -> list[str]:
        """The committed versions of ``name`` (locally its ``vNNNN`` folders; on object
        storage the numbers with a marker: one listing), oldest first."""
        names = fsio.listdir(join(self.root, name))
        if self.remote:
            names = [v[: -len(_MARKER)] for v in names if v.endswith(_MARKER)]
        return sorted((v for v in names if _VERSION.match(v)), key=lambda v: int(v[1:]))

    def _numbers(self, name: str) -> set[str]:
        """Every number taken on object storage: committed, claimed, or half uploaded."""
        names = fsio.listdir(join(self.root, name))
        return {v for v in (n.split(".", 1)[0] for n in names) if _VERSION.match(v)}

    def _committed(self, name: str, version: str) -> bool:
        if self.remote:
            return fsio.exists(join(self.root, name, version + _MARKER))
        return os.path.isdir(os.path.join(self.root, name, version))

    def versions(self, name: str) -> list[Entry]:
        """Every committed version of ``name``, oldest first."""
        base = join(self.root, name)
        return [Entry(name, v, join(base, v)) for v in self._version_dirs(name)]

    def latest(self, name: str, dataset_id: str | None = None) -> Entry | None:
        """The newest version of ``name`` (trained on ``dataset_id`` when given)."""
        found = [
            e for e in self.versions(name)
            if dataset_id is None or e.meta().get("dataset_id") == dataset_id
        ]  # fmt: skip
        return found[-1] if found else None

    def names(self) -> list[str]:
        """Every model name with at least one version."""
        return sorted(
            n for n in fsio.listdir(self.root)
            if not n.startswith(("_", ".")) and self._version_dirs(n)
        )  # fmt: skip

    def resolve(self, ref: str | ModelRef) -> Entry:
        """``NAME`` (its newest version), ``NAME:VERSION`` (``v0003``, ``v3`` or ``3``) or an
        alias (``champion``) → its Entry (``parse_ref`` reads the text); NotRegistered says
        what is missing, BadReference what is malformed."""
        r = ref if isinstance(ref, ModelRef) else parse_ref(ref)
        if r.version is None and r.name in self.aliases():
            entry = self.alias(r.name)
            if entry is None:
                raise NotRegistered(f"alias {r.name!r} names a version that no longer exists")
            return entry
        if r.version is None:
            entry = self.latest(r.name)
            if entry is None:
                if r.champion:
                    raise NotRegistered(
                        f"no champion in {self.root}: promote one with "
                        "drivecast models promote NAME[:VERSION]"
                    )
                known = ", ".join(self.names()) or "none"
                raise NotRegistered(f"no model {r.name!r} in {self.root} (registered: {known})")
            return entry
        if not self._committed(r.name, r.version):
            have = ", ".join(e.version for e in self.versions(r.name)) or "none"
            raise NotRegistered(
                f"no version {r.version} of {r.name!r} in {self.root} (versions: {have})"
            )
        return Entry(r.name, r.version, join(self.root, r.name, r.version))

    def model_name(self, text: str) -> str:
        """The model a verb that trains names (``trained_ref``): ``NAME`` itself, or the
        model of the version an alias (``champion``) points at; NotRegistered when the alias
        is not set."""
        r = trained_ref(text)
        if r.champion or r.name in self.aliases():
            return self.resolve(r).name
        return r.name

    # --------------------------------------------------------------------------- aliases

    def alias_path(self, alias: str = CHAMPION) -> str:
        """The alias's file (an object on object storage)."""
        return join(self.root, ALIASES, f"{alias}.json")

    def alias_stamp(self, alias: str = CHAMPION) -> str | None:
        """What changes whenever ``alias`` is promoted (a local file's inode, mtime and content
        hash, an object's ETag or generation; None while unset): one small read or ``HEAD``,
        the server's cheap watch."""
        return fsio.version_token(self.alias_path(alias))

    def aliases(self) -> list[str]:
        """The aliases set in this registry."""
        names = fsio.listdir(join(self.root, ALIASES))
        return sorted(f[: -len(".json")] for f in names if f.endswith(".json"))

    def alias_record(self, alias: str = CHAMPION) -> dict[str, Any] | None:
        """The alias file's content (model, version, promoted_at, previous, reason) or None."""
        try:
            return read_json(self.alias_path(alias))
        except FileNotFoundError:
            return None

    def alias(self, alias: str = CHAMPION) -> Entry | None:
        """The Entry the alias names, or None when it is not set (or names a deleted version)."""
        rec = self.alias_record(alias)
        if rec is None or not self._committed(rec["model"], rec["version"]):
            return None
        return Entry(rec["model"], rec["version"], join(self.root, rec["model"], rec["version"]))

    def promote(self, ref: str, alias: str = CHAMPION, reason: str = "") -> Entry:
        """Point ``alias`` at the version ``ref`` names (``NAME`` means its newest), atomically;
        the record keeps the previous target and ``reason``. Returns the new target.
        AliasMoved when another promotion replaced the alias after this one read it."""
        if not _NAME.match(alias):
            raise ValueError(f"alias {alias!r} must be letters, digits, '_', '.', '-'")
        if ref == alias or ref in self.aliases():
            raise ValueError(f"promote a model version (NAME[:VERSION]), not the alias {ref!r}")
        entry = self.resolve(ref)
        old, token = self._read_alias(alias)
        record = {"alias": alias, "model": entry.name, "version": entry.version,
                  "promoted_at": utc_now(), "reason": reason,
                  "previous": None if old is None else
                  {"model": old["model"], "version": old["version"]}}  # fmt: skip
        self._replace_alias(alias, record, token, entry)
        return entry

    def _read_alias(self, alias: str) -> tuple[dict[str, Any] | None, str | None]:
        """The alias's record and version token as one promotion reads them (None, None
        while unset)."""
        seen = fsio.read_versioned(self.alias_path(alias))
        return (None, None) if seen is None else (json.loads(seen[0]), seen[1])

    def _replace_alias(
        self, alias: str, record: dict[str, Any], token: str | None, entry: Entry
    ) -> None:
        """Write ``record`` only if the alias is still the one whose token is ``token``."""
        path = self.alias_path(alias)
        try:
            if self.remote:
                if token is None:
                    fsio.write_bytes(path, json_bytes(record), exclusive=True)
                else:
                    fsio.write_bytes(path, json_bytes(record), if_match=token)
                return
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with _locked(os.path.join(os.path.dirname(path), ".lock")):
                if fsio.version_token(path) != token:
                    raise fsio.Conflict(path)
                write_json(path, record)
        except (fsio.Conflict, FileExistsError):
            now = self.alias_record(alias)
            target = f"{now['model']}:{now['version']}" if now else "unset"
            raise AliasMoved(
                f"{alias} was promoted by someone else meanwhile (now {target}), so "
                f"{entry.ref} was not promoted: promote it again if it still should be"
            ) from None

    # ------------------------------------------------------------------------- benchmark

    def benchmark_path(self) -> str:
        """The frozen benchmark's file (retraining/frozen_set.py says what it holds)."""
        return join(self.root, BENCHMARK_DIR, BENCHMARK)

    def benchmark_record(self) -> dict[str, Any] | None:
        """The frozen benchmark's record, or None before the first retraining cycle made it."""
        try:
            return read_json(self.benchmark_path())
        except FileNotFoundError:
            return None

    def set_benchmark(self, record: dict[str, Any]) -> None:
        """Replace the frozen benchmark's record atomically."""
        if not self.remote:
            os.makedirs(os.path.dirname(self.benchmark_path()), exist_ok=True)
        write_json(self.benchmark_path(), record)


@contextlib.contextmanager
def _locked(path: str) -> Iterator[None]:
    """An exclusive, blocking ``flock`` on ``path`` (held for milliseconds)."""
    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
