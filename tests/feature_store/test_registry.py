"""The feature registry and the recipes: columns exist, recipes say what they mean, splits."""

from __future__ import annotations

import dataclasses

import pytest

from feature_store import recipes as reg
from feature_store.features import PAPER_FEATURES, PAPER_TARGETS
from feature_store.recipes import (
    CORRECTED_RECIPE,
    FEATURES,
    PAPER_RECIPE,
    RECIPES,
    Recipe,
    Smoothing,
    assign_splits,
    get_recipe,
)
from feature_store.schema import EMBEDDINGS, FRAMES


def test_every_feature_column_exists_in_its_table_with_the_schema_unit():
    for f in FEATURES.values():
        table = FRAMES if f.table == "frames" else EMBEDDINGS
        col = table.column(f.column)  # KeyError if missing
        assert (f.unit, f.frame) == (col.unit, col.frame), f.name
        assert f.description and f.version >= 1
    frames_features = [f for f in FEATURES.values() if f.group != reg.EMBEDDING]
    assert all(f.table == "frames" and f.column in FRAMES.names for f in frames_features)


def test_groups_hold_the_paper_and_corrected_names():
    assert [f.name for f in reg.features_in(reg.PAPER)] == list(PAPER_FEATURES)
    assert [f.name for f in reg.features_in(reg.PAPER_TARGET)] == list(PAPER_TARGETS)
    assert [f.name for f in reg.features_in(reg.CORRECTED_TARGET)] == [
        "accel_long_mps2",
        "accel_lat_mps2",
    ]
    emb = reg.features_in(reg.EMBEDDING)
    assert [f.camera for f in emb] == list(reg.CAMERAS)
    assert all(f.table == "embeddings" and f.column == "embedding" for f in emb)
    assert FEATURES["front_gap_m"].frame == "" and FEATURES["front_dy_m"].frame == "vehicle"
    with pytest.raises(KeyError, match="no feature"):
        reg.get_feature("nope")


def test_paper_recipe_is_the_authors():
    r = get_recipe("paper")
    assert r.input_names == PAPER_FEATURES + PAPER_TARGETS and len(r.input_names) == 15
    assert r.targets == ("ax", "ay", "az")
    assert r.smoothing == r.target_smoothing == Smoothing("centred", 9)
    assert (r.past, r.future, r.stride, r.split_rule, r.detector) == (10, 5, 1, "tar", "paper")
    assert not r.causal


def test_corrected_recipe_is_causal_vehicle_frame():
    r = get_recipe("corrected")
    assert reg.DEFAULT_RECIPE == "corrected"
    assert r.smoothing.kind == "trailing" and r.smoothing.following == 0 and r.causal
    assert r.targets == ("accel_long_mps2", "accel_lat_mps2")
    assert r.input_names[-2:] == r.targets and len(r.input_names) == 13
    assert r.split_rule == "segment" and r.detector == "corrected"
    assert not set(r.input_names) & {"vx", "vy", "vz", "dx", "dy", "ax", "ay", "az"}
    for name in r.input_names:
        assert FEATURES[name].frame in ("vehicle", ""), name


def test_the_womd_recipe_is_the_corrected_one_with_the_signal_ahead():
    womd, corrected = get_recipe("womd"), get_recipe("corrected")
    assert womd.inputs == corrected.inputs + ("signal_ahead_state", "signal_ahead_dist_m")
    same = dataclasses.replace(womd, name="corrected", inputs=corrected.inputs)
    assert dataclasses.replace(same, description=corrected.description) == corrected
    assert [f.name for f in reg.features_in(reg.SIGNAL)] == list(womd.inputs[-2:])
    assert FEATURES["signal_ahead_dist_m"].unit == "m"
    assert womd.recipe_id != corrected.recipe_id
    # The corrected recipe does not change: its inputs hold no signal feature.
    assert not {"signal_ahead_state", "signal_ahead_dist_m"} & set(corrected.input_names)


def test_recipe_ids_stable_and_sensitive():
    assert CORRECTED_RECIPE.recipe_id == get_recipe("corrected").recipe_id
    assert CORRECTED_RECIPE.recipe_id != PAPER_RECIPE.recipe_id
    assert CORRECTED_RECIPE.with_params(past=8).recipe_id != CORRECTED_RECIPE.recipe_id
    assert CORRECTED_RECIPE.with_params().recipe_id == CORRECTED_RECIPE.recipe_id
    other = dataclasses.replace(CORRECTED_RECIPE, smoothing=Smoothing("trailing", 3))
    assert other.recipe_id != CORRECTED_RECIPE.recipe_id
    assert Recipe.from_definition(PAPER_RECIPE.definition()) == PAPER_RECIPE
    assert set(RECIPES) == {"paper", "corrected", "womd"}
    with pytest.raises(KeyError, match="no recipe"):
        get_recipe("nope")


def test_recipe_validation():
    with pytest.raises(ValueError, match="detector"):
        dataclasses.replace(CORRECTED_RECIPE, inputs=("dx", "speed_long_mps"))
    with pytest.raises(ValueError, match="odd"):
        Smoothing("centred", 4)
    with pytest.raises(ValueError, match="kind"):
        Smoothing("gaussian", 3)
    with pytest.raises(ValueError, match="past"):
        CORRECTED_RECIPE.with_params(past=0)
    with pytest.raises(ValueError, match="frames feature"):
        dataclasses.replace(CORRECTED_RECIPE, inputs=("embedding_front",))
    with pytest.raises(ValueError, match="repeats"):
        dataclasses.replace(CORRECTED_RECIPE, inputs=("accel_long_mps2",))


def test_tar_split_rule():
    got = assign_splits(
        {"a": "training", "b": "validation", "c": "testing", "d": "unknown"}, PAPER_RECIPE
    )
    assert got == {"a": "train", "b": "test", "c": "test"}  # a lone training segment trains


def test_tar_split_rule_carves_validation_from_the_training_tars_as_corrected_does():
    segs = {f"train-{i}": "training" for i in range(20)} | {"v": "validation", "t": "testing"}
    paper, corrected = assign_splits(segs, PAPER_RECIPE), assign_splits(segs, CORRECTED_RECIPE)
    assert paper == corrected
    assert sum(v == "val" for v in paper.values()) == 4 and paper["v"] == paper["t"] == "test"
    assert PAPER_RECIPE.version == 2  # the split changed what the recipe builds


def test_segment_split_rule():
    segs = {f"train-{i}": "training" for i in range(50)}
    segs |= {"v": "validation", "t": "testing"} | {f"u-{i}": "unknown" for i in range(30)}
    got = assign_splits(segs, CORRECTED_RECIPE)
    assert set(got) == set(segs)  # every segment exactly one split
    assert got["v"] == got["t"] == "test"
    train_part = [got[s] for s in segs if s.startswith("train-")]
    assert set(train_part) == {"train", "val"} and 3 <= train_part.count("val") <= 20
    assert set(got[s] for s in segs if s.startswith("u-")) == {"train", "val", "test"}
    # stable: the same name lands in the same split whatever else is in the store
    more = assign_splits(segs | {f"train-{i}": "training" for i in range(50, 80)}, CORRECTED_RECIPE)
    assert all(more[s] == got[s] for s in segs)
    # two training segments: one each
    two = assign_splits({"x": "training", "y": "training"}, CORRECTED_RECIPE)
    assert sorted(two.values()) == ["train", "val"]
    low = next(f"s{i}" for i in range(100) if reg.segment_fraction(f"s{i}") < 0.2)
    assert assign_splits({low: "training"}, CORRECTED_RECIPE) == {low: "train"}  # alone: train
    assert 0 <= reg.segment_fraction("abc") < 1
    assert reg.segment_fraction("abc") == reg.segment_fraction("abc")


def test_a_scenario_and_its_followers_share_one_split():
    """WOMD follower segments (``<scenario>/<track>``) go where their scenario goes, by the
    threshold and by the top-ups alike, so one scenario's traffic is never in train and val."""
    segs = {f"sc{i}": "training" for i in range(12)}
    segs |= {f"sc{i}/{t}": "training" for i in range(12) for t in range(1 + i % 4)}
    segs |= {"vs": "validation", "vs/3": "validation"}
    got = assign_splits(segs, CORRECTED_RECIPE)
    assert set(got) == set(segs)
    for seg in segs:
        assert got[seg] == got[seg.split("/")[0]], seg
    assert {got[s] for s in segs if s.startswith("sc")} == {"train", "val"}
    assert got["vs/3"] == "test"
    assert reg.segment_fraction("sc1/7") == reg.segment_fraction("sc1")
    # two scenarios with followers: one group each, however many followers one has
    two = assign_splits({"a": "training", "a/1": "training", "a/2": "training",
                         "b": "training"}, CORRECTED_RECIPE)  # fmt: skip
    assert two["a"] == two["a/1"] == two["a/2"] != two["b"]
    # one scenario alone: train keeps all of it
    assert set(assign_splits({"a": "training", "a/1": "training"}, CORRECTED_RECIPE).values()) == {
        "train"
    }


def test_val_is_topped_up_to_a_fifth_of_the_training_segments():
    from feature_store.recipes import assign_splits, get_recipe, segment_fraction

    recipe = get_recipe("corrected")
    # 18 training segments whose fractions all lie above val_fraction: the threshold draws none
    names = [f"seg-{i}" for i in range(400) if segment_fraction(f"seg-{i}") >= 0.25][:18]
    got = assign_splits({n: "training" for n in names}, recipe)
    val = sorted((n for n in names if got[n] == "val"), key=segment_fraction)
    assert len(val) == 3 and val == sorted(names, key=segment_fraction)[:3]
    assert sum(v == "train" for v in got.values()) == 15
