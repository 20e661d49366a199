"""The report: the paper's table beside ours, timings, plots, CSV."""

import csv

from training.registry import Registry
from training.report import write_report


def test_report_writes_tables_and_plots(trained, tmp_path):
    session, entries = trained
    out = tmp_path / "reports"
    md = write_report(Registry(session.options.models_dir), str(out))
    text = open(md).read()
    assert "data differ" in text
    assert "0.3179" in text and "0.1379" in text  # the paper's LSTM figures beside ours
    assert "LSTM + all cameras (store-trained encoder)" in text
    assert "lstm_front" in text and ("beats lstm_12" in text or "does not beat lstm_12" in text)
    assert "lstm_all / lstm_12 per epoch" in text
    rows = list(csv.DictReader(open(out / "mae.csv")))
    ours = {r["model"]: r for r in rows}
    m = entries["nn"].metrics()
    assert float(ours["nn"]["MAE x"]) == round(m["mae_x"], 4)
    assert ours["nn"]["paper MAE x"] == "0.4014"
    timing = list(csv.DictReader(open(out / "timing.csv")))
    assert {r["model"] for r in timing} >= {"lstm_12", "lstm_all", "xgboost"}
    for png in ("learning_curves.png", "pred_vs_true.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
