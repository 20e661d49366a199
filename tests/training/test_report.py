"""The report: trivial baselines first, intervals, honest orderings, smoke runs marked, figures
fit for a paper, a timing table that adds up."""

import csv

import numpy as np
import pytest

from training.registry import Registry
from training.report import QUICK, NoModels, write_report

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def report(trained, tmp_path_factory):
    session, entries = trained
    out = tmp_path_factory.mktemp("reports")
    md = write_report(Registry(session.config.models_dir), str(out))
    return out, open(md).read(), entries


def test_baselines_come_first_and_every_mae_has_an_interval(report):
    out, text, entries = report
    rows = list(csv.DictReader(open(out / "mae.csv")))
    assert [r["model"] for r in rows[:2]] == ["persist", "zero"]
    ours = {r["model"]: r for r in rows}
    m = entries["nn"].metrics()
    assert float(ours["nn"]["MAE x"]) == round(m["mae_x"], 4)
    assert ours["nn"]["paper MAE x"] == "0.4014"
    for r in rows:
        for a in ("x", "y"):
            lo, mid, hi = (float(r[f"MAE {a}{s}"]) for s in (" low", "", " high"))
            assert lo <= mid <= hi, r["model"]
    assert "0.3179" in text and "LSTM + all cameras (store-trained encoder)" in text
    assert "data differ" in text


def test_smoke_runs_are_marked_at_the_top_and_beside_each_row(report):
    out, text, _ = report
    assert text.splitlines()[2].startswith(f"> **{QUICK}.**")
    rows = list(csv.DictReader(open(out / "mae.csv")))
    quick = {r["model"]: r["note"] for r in rows}
    assert quick["lstm_12"] == QUICK and quick["persist"] == ""  # persist has no quick mode
    assert f"| lstm_12 | {QUICK} |" in text


def test_differences_to_persist_and_lstm_12_with_intervals(report):
    out, text, entries = report
    rows = {r["model"]: r for r in csv.DictReader(open(out / "differences.csv"))}
    nn, persist = entries["nn"].predictions(), entries["persist"].predictions()
    want = np.abs(nn[0] - nn[1])[..., 0].mean() - np.abs(persist[0] - persist[1])[..., 0].mean()
    r = rows["nn"]
    assert float(r["diff x vs persist"]) == pytest.approx(want, abs=1e-4)
    assert (
        float(r["low x vs persist"])
        <= float(r["diff x vs persist"])
        <= float(r["high x vs persist"])
    )
    assert rows["lstm_12"]["diff x vs lstm_12"] == "–"
    assert "## Orderings" in text and "Learned models that do not beat persistence" in text


def test_an_ordering_is_claimed_only_outside_the_noise(report):
    _, text, _ = report
    section = text.split("## Orderings")[1].split("## Training time")[0]
    claims = [line for line in section.splitlines() if line.startswith("- ")]
    assert claims
    for line in claims:
        claim = line.split("): ", 1)[1]  # after "- x (accel_long_mps2): "
        assert ("within noise" in claim) != (" beats " in claim.split(" (")[0]), line
        if "within noise" in line:
            lo, hi = (float(v) for v in line.split("[")[1].split("]")[0].split(","))
            assert lo <= 0 <= hi, line


def test_figures_are_png_at_150_dpi_and_pdf(report):
    from PIL import Image

    out, text, _ = report
    for name in ("learning_curves", "pred_vs_true", "mae_by_horizon", "time_plot"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        dpi = Image.open(png).info.get("dpi", (0, 0))
        assert round(dpi[0]) >= 150, (name, dpi)
        assert (out / f"{name}.pdf").read_bytes()[:5] == b"%PDF-"
        assert f"({name}.png)" in text


def test_the_timing_table_adds_up(report):
    out, _, _ = report
    for r in csv.DictReader(open(out / "timing.csv")):
        parts = ["data prep s", "embedding s", "fit s", "evaluate s", "register s", "other s"]
        total = sum(float(r[p]) for p in parts if r[p] != "–")
        assert float(r["wall s"]) == pytest.approx(total, abs=0.03), r["model"]
        assert abs(float(r["other s"])) < 0.5, r["model"]
        if r["epochs"] != "–":
            ep = int(r["epochs"]) * float(r["s / epoch"])
            assert float(r["in epochs s"]) == pytest.approx(ep, abs=0.01 * int(r["epochs"]))
            fit = float(r["in epochs s"]) + float(r["fit outside epochs s"])
            assert float(r["fit s"]) == pytest.approx(fit, abs=0.02)


def test_no_models_says_so(tmp_path):
    with pytest.raises(NoModels, match="no models in .*: run drivecast train"):
        write_report(Registry(str(tmp_path / "empty")), str(tmp_path / "out"))
