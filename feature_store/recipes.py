"""The feature registry and the recipes, declared as code in one place (Feast-style).

A ``Feature`` names one column of a store table with a version; its description, unit and
frame of reference are read from schema.py, never retyped. A ``Recipe`` is everything that turns
the store into a training set: input features, targets, smoothing, window lengths, stride,
split rule and front-car detector. Its ``recipe_id`` hashes the whole definition, the resolved
features (with their versions) included, so any change to what a recipe means changes its id.

Three recipes ship (docs/PAPER.md, docs/DESIGN.md):

``paper``
    The seed paper's recipe as its authors computed it: the 12 features plus the 3 past
    acceleration components as inputs (15 columns, as in their code), targets ``ax ay az``
    (global frame; all three are predicted and reported, though the paper's table shows x
    and y only), a centred 9-point moving average of every input and target series, split by
    tar (``validation`` and ``testing`` tars test; ``training`` tars train, with a validation
    part for early stopping carved from their segments as the corrected recipe carves it:
    version 2; version 1 had none, so its models early-stopped on nothing). The centred
    average of the last observed frames reads the 4 frames after them, which are frames the
    model must predict: **future information leaks into the inputs**. Kept on purpose, so the
    paper's table can be rerun; ``tests/feature_store/test_datasets.py`` shows the leak.
    One deviation from the authors' code: they drew clips at random with replacement; every
    recipe here takes every valid window once (stride 1), so no window is duplicated.
    Smoothing restarts at a time break (a gap or duplicate timestamp): averaging across missing
    frames mixes unrelated instants. Real Waymo segments are evenly sampled, so on the
    authors' data this is their whole-segment average.

``womd``
    The corrected recipe with the two signal features added (``signal_ahead_state``,
    ``signal_ahead_dist_m``): in the perception data a light sits only in the camera's pixels;
    in the Motion dataset it is data (its map's lanes and signal states). Segments without a
    map (v1, v2) have them NULL, so this recipe's windows come from Motion dataset scenarios.

``corrected`` (the default)
    Vehicle-frame inputs from the path-following detector, a *trailing* 5-point average
    (causal: no frame after the last observed one reaches an input), the past longitudinal
    and lateral accelerations (trailing-smoothed alike) as inputs, targets
    ``accel_long_mps2 accel_lat_mps2`` with a centred 5-point average (allowed: targets never
    enter an input), split by segment (see ``assign_splits``).

Why the corrected inputs are these (``CORRECTED_FEATURES``): the car's own speed along and
across its heading, its yaw rate and the path curvature (the road's bend that the detector
follows), whether a front car is there at all (``front_found``: without it a missing car and a
car at gap 0 both read 0, the paper's convention), the path gap to it, its lateral offset, the
closing speeds along and across, the front car's own acceleration, and the traffic count
``num_v_labels``. Left out: ``front_dx_m`` (the path gap says the same, better on a bend),
``front_speed_*`` (own speed plus relative speed), ``front_rel_accel_long_mps2`` (front
acceleration minus the past own acceleration, both inputs already) and ``front_accel_lat_mps2``
(metadata noise on a quantity car-following hardly depends on). A linear combination of
inputs adds nothing a model cannot form and only doubles the noise it sees.

Why the trailing window is 5 (0.5 s at 10 Hz): the accelerations are velocity differences,
noisy frame to frame; a trailing average of w frames delays the signal by (w - 1) / 2 frames,
so 5 costs 0.2 s of lag and 9 would cost 0.4 s, almost half the 1 s the model observes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from feature_store.features import PAPER_FEATURES, PAPER_TARGETS, SIGNAL_FEATURES
from feature_store.schema import CAMERAS, EMBEDDINGS, FRAMES, Table

# Feature groups.
PAPER, PAPER_TARGET = "paper", "paper_target"
CORRECTED, CORRECTED_TARGET = "corrected", "corrected_target"
EMBEDDING = "embedding"
SIGNAL = "signal"  # the traffic signal ahead, from a Motion dataset map (features.py)
GROUPS = (PAPER, PAPER_TARGET, CORRECTED, CORRECTED_TARGET, EMBEDDING, SIGNAL)

SMOOTHING_KINDS = ("centred", "trailing")
SPLIT_RULES = ("tar", "segment")
DETECTORS = ("paper", "corrected")
DATASET_SPLITS = ("train", "val", "test")

_TABLES: dict[str, Table] = {FRAMES.name: FRAMES, EMBEDDINGS.name: EMBEDDINGS}


@dataclass(frozen=True)
class Feature:
    """One named, versioned feature: a column of a store table and what it means.

    ``unit`` and ``frame`` (global | vehicle | "") are the schema column's. ``detector`` says
    which front-car detector produced it ("paper" | "corrected" | "" for none). Embedding
    features name the ``embeddings`` table and one ``camera``; the trainer joins them to a
    dataset's windows by (segment, timestamp_micros).
    """

    name: str
    column: str
    version: int
    description: str
    unit: str
    frame: str
    group: str
    table: str = FRAMES.name
    detector: str = ""
    camera: str = ""

    def __post_init__(self) -> None:
        if self.group not in GROUPS:
            raise ValueError(f"feature {self.name!r}: group {self.group!r} not in {GROUPS}")
        if self.table not in _TABLES:
            raise ValueError(f"feature {self.name!r}: unknown table {self.table!r}")
        _TABLES[self.table].column(self.column)  # KeyError names the missing column

    def definition(self) -> dict[str, Any]:
        """The feature as plain JSON data (what recipe ids and manifests hash and record)."""
        return asdict(self)


def _frames_feature(
    name: str, group: str, version: int = 1, detector: str = "", column: str | None = None
) -> Feature:
    """A feature over a FRAMES column, its description, unit and frame taken from the schema."""
    col = FRAMES.column(column or name)
    return Feature(
        name, col.name, version, col.description, col.unit, col.frame, group, detector=detector
    )


_PAPER_DETECTOR_COLUMNS = ("dx", "dy", "vfx", "vfy", "vfz", "afx", "afy", "afz")

CORRECTED_FEATURES = (
    "speed_long_mps",
    "speed_lat_mps",
    "yaw_rate_rps",
    "path_curvature_per_m",
    "front_found",
    "front_gap_m",
    "front_dy_m",
    "front_rel_speed_long_mps",
    "front_rel_speed_lat_mps",
    "front_accel_long_mps2",
    "num_v_labels",
)
CORRECTED_TARGETS = ("accel_long_mps2", "accel_lat_mps2")
# Registered beside the recipe's choice so another recipe may use them (module docstring).
_OTHER_CORRECTED = (
    "front_dx_m",
    "front_speed_long_mps",
    "front_speed_lat_mps",
    "front_accel_lat_mps2",
    "front_rel_accel_long_mps2",
)


def _build_features() -> dict[str, Feature]:
    feats: list[Feature] = []
    for name in PAPER_FEATURES:
        det = "paper" if name in _PAPER_DETECTOR_COLUMNS else ""
        feats.append(_frames_feature(name, PAPER, detector=det))
    feats += [_frames_feature(n, PAPER_TARGET) for n in PAPER_TARGETS]
    for name in CORRECTED_FEATURES + _OTHER_CORRECTED:
        if name in PAPER_FEATURES:  # num_v_labels: one feature, used by both recipes
            continue
        det = "corrected" if name.startswith("front_") else ""
        feats.append(_frames_feature(name, CORRECTED, detector=det))
    feats += [_frames_feature(n, CORRECTED_TARGET) for n in CORRECTED_TARGETS]
    feats += [_frames_feature(n, SIGNAL) for n in SIGNAL_FEATURES]
    emb = EMBEDDINGS.column("embedding")
    for cam in CAMERAS:
        feats.append(
            Feature(
                name=f"embedding_{cam.lower()}",
                column=emb.name,
                version=1,
                description=f"{emb.description}, {cam} camera image",
                unit=emb.unit,
                frame=emb.frame,
                group=EMBEDDING,
                table=EMBEDDINGS.name,
                camera=cam,
            )
        )
    out: dict[str, Feature] = {}
    for f in feats:
        if f.name in out:
            raise ValueError(f"feature {f.name!r} registered twice")
        out[f.name] = f
    return out


FEATURES: dict[str, Feature] = _build_features()


def get_feature(name: str) -> Feature:
    """The registered feature ``name``; KeyError lists the known names."""
    try:
        return FEATURES[name]
    except KeyError:
        raise KeyError(f"no feature {name!r}; known: {sorted(FEATURES)}") from None


def features_in(group: str) -> list[Feature]:
    """The registered features of ``group``, in registration order."""
    return [f for f in FEATURES.values() if f.group == group]


@dataclass(frozen=True)
class Smoothing:
    """A moving average over time inside one evenly sampled run (feature_store.smoothing).

    ``centred``: rows t - k .. t + k, k = (window - 1) / 2 (window odd); reads the future.
    ``trailing``: rows t - window + 1 .. t; causal. Windows shrink at a run's ends. ``window``
    1 is no smoothing.
    """

    kind: str
    window: int

    def __post_init__(self) -> None:
        if self.kind not in SMOOTHING_KINDS:
            raise ValueError(f"smoothing kind {self.kind!r} not in {SMOOTHING_KINDS}")
        if self.window < 1:
            raise ValueError(f"smoothing window must be >= 1, got {self.window}")
        if self.kind == "centred" and self.window % 2 == 0:
            raise ValueError(f"a centred window must be odd, got {self.window}")

    @property
    def preceding(self) -> int:
        """Rows before the current one that the average reads."""
        return (self.window - 1) // 2 if self.kind == "centred" else self.window - 1

    @property
    def following(self) -> int:
        """Rows after the current one that the average reads (0: causal)."""
        return (self.window - 1) // 2 if self.kind == "centred" else 0


@dataclass(frozen=True)
class Recipe:
    """Everything that turns the store's frames into windows of (inputs, targets).

    ``inputs`` and ``targets`` are registered frames-feature names. With
    ``past_targets_as_inputs`` the targets of the observed frames are appended to the inputs
    (smoothed with ``smoothing``, as inputs). ``past`` observed frames predict the targets of
    the ``future`` frames after them; windows start every ``stride`` frames of a run and never
    cross a segment or a time break. ``split_rule``: "tar" (the frames' split column) or
    "segment" (see ``assign_splits``); ``val_fraction`` / ``test_fraction`` drive the latter.
    ``detector`` says whose front-car columns the inputs are.
    """

    name: str
    version: int
    inputs: tuple[str, ...]
    targets: tuple[str, ...]
    past_targets_as_inputs: bool
    smoothing: Smoothing
    target_smoothing: Smoothing
    split_rule: str
    detector: str
    description: str
    past: int = 10
    future: int = 5
    stride: int = 1
    val_fraction: float = 0.2
    test_fraction: float = 0.2
    tags: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        for n in self.inputs + self.targets:
            f = get_feature(n)
            if f.table != FRAMES.name:
                raise ValueError(f"recipe {self.name!r}: {n!r} is not a frames feature")
            if f.detector and f.detector != self.detector:
                raise ValueError(
                    f"recipe {self.name!r} uses the {self.detector} detector, "
                    f"but {n!r} comes from the {f.detector} one"
                )
        if not self.inputs or not self.targets:
            raise ValueError(f"recipe {self.name!r} needs inputs and targets")
        names = self.input_names
        if len(set(names)) != len(names) or len(set(self.targets)) != len(self.targets):
            raise ValueError(f"recipe {self.name!r} repeats a feature")
        if self.split_rule not in SPLIT_RULES:
            raise ValueError(f"split rule {self.split_rule!r} not in {SPLIT_RULES}")
        if self.detector not in DETECTORS:
            raise ValueError(f"detector {self.detector!r} not in {DETECTORS}")
        for what, n in (("past", self.past), ("future", self.future), ("stride", self.stride)):
            if not isinstance(n, int) or n < 1:
                raise ValueError(f"{what} must be an integer >= 1, got {n!r}")
        if not (0 <= self.val_fraction and 0 <= self.test_fraction):
            raise ValueError("split fractions must be >= 0")
        if self.val_fraction + self.test_fraction >= 1:
            raise ValueError("val_fraction + test_fraction must leave a train part")

    @property
    def input_names(self) -> tuple[str, ...]:
        """The input columns in order: the features, then the past targets when used."""
        return self.inputs + (self.targets if self.past_targets_as_inputs else ())

    @property
    def causal(self) -> bool:
        """Whether no frame after a window's last observed frame can reach its inputs."""
        return self.smoothing.following == 0

    def with_params(
        self, past: int | None = None, future: int | None = None, stride: int | None = None
    ) -> Recipe:
        """This recipe with other window lengths or stride (None keeps the recipe's)."""
        return replace(
            self,
            past=self.past if past is None else past,
            future=self.future if future is None else future,
            stride=self.stride if stride is None else stride,
        )

    def definition(self) -> dict[str, Any]:
        """The full definition as JSON data, with every feature's own definition resolved."""
        d = asdict(self)
        for k in ("inputs", "targets", "tags"):
            d[k] = list(d[k])
        d["features"] = {n: get_feature(n).definition() for n in self.input_names + self.targets}
        return d

    @classmethod
    def from_definition(cls, d: dict[str, Any]) -> Recipe:
        """The recipe back from ``definition()`` (e.g. a dataset manifest's)."""
        kw = {k: v for k, v in d.items() if k != "features"}
        for k in ("inputs", "targets", "tags"):
            kw[k] = tuple(kw[k])
        kw["smoothing"] = Smoothing(**kw["smoothing"])
        kw["target_smoothing"] = Smoothing(**kw["target_smoothing"])
        return cls(**kw)

    @property
    def recipe_id(self) -> str:
        """A short hash of ``definition()``: equal ids mean the same recipe."""
        text = json.dumps(self.definition(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


PAPER_RECIPE = Recipe(
    name="paper",
    version=2,
    inputs=PAPER_FEATURES,
    targets=PAPER_TARGETS,
    past_targets_as_inputs=True,
    smoothing=Smoothing("centred", 9),
    target_smoothing=Smoothing("centred", 9),
    split_rule="tar",
    detector="paper",
    description=(
        "the seed paper as its authors computed it: 12 features + 3 past accelerations, "
        "global-frame targets ax ay az, centred 9-point smoothing (leaks the future into "
        "inputs), split by tar with a validation part of the training tars' segments"
    ),
)

CORRECTED_RECIPE = Recipe(
    name="corrected",
    version=1,
    inputs=CORRECTED_FEATURES,
    targets=CORRECTED_TARGETS,
    past_targets_as_inputs=True,
    smoothing=Smoothing("trailing", 5),
    target_smoothing=Smoothing("centred", 5),
    split_rule="segment",
    detector="corrected",
    description=(
        "vehicle-frame inputs from the path-following detector, trailing (causal) 5-point "
        "smoothing, past accelerations as inputs, longitudinal and lateral targets, "
        "split by segment"
    ),
)

WOMD_RECIPE = replace(
    CORRECTED_RECIPE,
    name="womd",
    inputs=CORRECTED_FEATURES + SIGNAL_FEATURES,
    description=(
        "the corrected recipe plus the traffic signal ahead on the car's lane (its stop level "
        "and distance), which only Motion dataset scenarios carry: a window of a segment "
        "without a map holds NULLs and is left out"
    ),
)

RECIPES: dict[str, Recipe] = {r.name: r for r in (CORRECTED_RECIPE, PAPER_RECIPE, WOMD_RECIPE)}
DEFAULT_RECIPE = CORRECTED_RECIPE.name


def get_recipe(name: str) -> Recipe:
    """The shipped recipe ``name``; KeyError lists the known names."""
    try:
        return RECIPES[name]
    except KeyError:
        raise KeyError(f"no recipe {name!r}; known: {sorted(RECIPES)}") from None


# ------------------------------------------------------------------------------------- splits


def split_group(segment: str) -> str:
    """The name a segment's split is drawn by: a WOMD follower segment's
    (``<scenario id>/<track id>``, ``drivecast etl --followers all``) is its scenario's, so
    every car of one scenario lands in the same split and the same traffic, seen from two
    cars, is never in both train and val; any other segment's is its own name."""
    return segment.split("/", 1)[0]


def segment_fraction(segment: str) -> float:
    """A stable number in [0, 1) from the segment's ``split_group`` (sha256; the same on every
    machine)."""
    digest = hashlib.sha256(split_group(segment).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def assign_splits(segment_splits: dict[str, str], recipe: Recipe) -> dict[str, str]:
    """Each segment's dataset split (train | val | test); segments left out are absent.

    ``segment_splits`` maps segment → its store split (training | validation | testing |
    unknown). Every segment gets exactly one split.

    ``tar`` (paper): validation and testing → test; unknown is left out (it came from no tar of
    either kind); training segments are split into train and val as below.
    ``segment`` (corrected): validation and testing → test. A training segment goes to val
    when ``segment_fraction`` < ``val_fraction``, else train. A threshold rather than a rank
    keeps a segment where it was when new segments arrive; but a small store can draw few
    fractions under it (18 segments once drew none), and early stopping on one segment is
    noise, so val is topped up with the lowest fractions to ``floor(val_fraction * n)``
    segments (at least one when n >= 2), and train keeps at least one; a lone training segment
    is train. An unknown segment: fraction < val → val, < val + test → test, else train.
    The segments of one ``split_group`` (a scenario and its followers) share their fraction,
    and the top-ups move whole groups, so a group is never split.
    """
    out: dict[str, str] = {}
    training: list[str] = []
    for seg, split in segment_splits.items():
        u = segment_fraction(seg)
        if split in ("validation", "testing"):
            out[seg] = "test"
        elif split == "training":
            training.append(seg)
            out[seg] = "val" if u < recipe.val_fraction else "train"
        elif recipe.split_rule == "segment":
            if u < recipe.val_fraction:
                out[seg] = "val"
            elif u < recipe.val_fraction + recipe.test_fraction:
                out[seg] = "test"
            else:
                out[seg] = "train"
    groups: dict[str, list[str]] = {}
    for seg in training:
        groups.setdefault(split_group(seg), []).append(seg)
    ranked = sorted(groups, key=lambda g: (segment_fraction(g), g))
    if len(ranked) == 1:  # a val part needs 2 training groups: train keeps the one
        for seg in training:
            out[seg] = "train"
    elif len(ranked) >= 2 and recipe.val_fraction > 0:
        wanted = max(1, int(recipe.val_fraction * len(training)))
        topped = 0
        for g in ranked:
            if topped >= wanted:
                break
            for seg in groups[g]:
                out[seg] = "val"
            topped += len(groups[g])
        if not any(out[s] == "train" for s in training):
            for seg in groups[ranked[-1]]:
                out[seg] = "train"
    return out
