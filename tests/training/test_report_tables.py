"""The report's tables from evaluations alone (no training): every target gets its columns."""

from __future__ import annotations

import numpy as np

from training.evaluate import Evaluation
from training.registry import Entry
from training.report import Row, differences, idm_section, mae_table, orderings, quick_note


def _row(model: str, k: int, **meta) -> Row:
    rng = np.random.default_rng(0)
    true = rng.normal(size=(6, 5, k)).astype(np.float32)
    ev = Evaluation(
        model=model,
        version="v0001",
        dataset_id="paper-x",
        target_names=["ax", "ay", "az"][:k],
        pred=np.zeros_like(true),
        true=true,
        segment=np.array(["a", "a", "a", "b", "b", "b"]),
        timestamp_micros=np.arange(6, dtype=np.int64),
        frame_index=np.arange(6, dtype=np.int32),
    )
    return Row(model, Entry(model, "v0001", "/nowhere"), meta, ev)


def test_a_third_target_gets_its_rmse_column_too():
    """The paper recipe predicts ax ay az: the table showed MAE z but not RMSE z."""
    row = _row("zero", 3)
    md_h, md_b, csv_h, csv_b = mae_table([row], {"zero": [None, None, None]})
    rmse_z = float(np.sqrt((row.ev.true[..., 2] ** 2).mean()))
    for header, body in ((md_h, md_b), (csv_h, csv_b)):
        assert "RMSE z" in header
        assert float(body[0][header.index("RMSE z")]) == round(rmse_z, 4)


def test_two_targets_have_no_z_column():
    md_h, _, csv_h, _ = mae_table([_row("zero", 2)], {"zero": [None, None]})
    assert "RMSE z" not in md_h and "RMSE z" not in csv_h and "RMSE y" in md_h


def test_with_persist_and_lstm_12_only_no_empty_heading_and_a_true_count():
    """Issue 20: with only persist and lstm_12, report.md had an empty "### The paper's
    orderings" heading, and said "1 of 2 models were trained" (with --quick), counting
    persist, which is not trained at all."""
    rows = [_row("persist", 2), _row("lstm_12", 2, options={"quick": True})]
    text = "\n".join(orderings(rows, differences(rows)))
    assert "### The paper's orderings" not in text
    assert "no pair is in this report" in text and "lstm_all vs lstm_12" in text
    note = quick_note(rows)
    assert "The one learned model, lstm_12, was trained with `--quick`" in note
    assert "of 2" not in note
    rows.append(_row("nn", 2, options={"quick": False}))
    assert "1 of the 2 learned models (lstm_12) was trained" in quick_note(rows)
    text = "\n".join(orderings(rows, differences(rows)))
    assert "### The paper's orderings" in text and "(the paper: lstm_12 beats nn)" in text
    assert quick_note([_row("persist", 2), _row("nn", 2, options={})]) == ""


def test_the_idm_section_gives_its_fit_parameters_and_validation_against_zero():
    params = {"a_max": 1.2, "v0": 14.0, "time_headway": 1.5, "s0": 20.0, "b": 2.0, "delta": 4.0}
    idm = {"fit": "soft_l1/all/rollout", "params": params, "at_bound": ["s0"],
           "fit_search": [{"fit": "linear/all/first", "val_mae": 0.5},
                          {"fit": "soft_l1/all/rollout", "val_mae": 0.4}],
           "val_windows": 10, "val_front_windows": 4, "val_mae": {"idm": 0.4, "zero": 0.45},
           "val_mae_front": {"idm": 0.25, "zero": 0.3}}  # fmt: skip
    text = "\n".join(idm_section([_row("zero", 2), _row("idm", 2, idm=idm)]))
    assert text.startswith("## The IDM's fit") and "`soft_l1/all/rollout`" in text
    assert "lowest validation MAE of 2 fits" in text
    assert "a_max 1.2 m/s², v0 14 m/s, time_headway 1.5 s, s0 20 m (at its bound)" in text
    assert "idm 0.4000, zero 0.4500 over all 10 windows" in text
    assert "idm 0.2500, zero 0.3000 over the 4 with a front car" in text
    assert idm_section([_row("zero", 2)]) == []
    # a version from before the named fits: the textbook fit, no validation line
    old = idm_section([_row("idm", 2, idm={"params": params, "at_bound": []})])
    assert "Fit `linear/all/first`;" in old[2] and not any("Validation" in x for x in old)
