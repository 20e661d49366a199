"""The report's tables from evaluations alone (no training): every target gets its columns."""

from __future__ import annotations

import numpy as np

from training.evaluate import Evaluation
from training.registry import Entry
from training.report import Row, mae_table


def _row(model: str, k: int) -> Row:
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
    return Row(model, Entry(model, "v0001", "/nowhere"), {}, ev)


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
