"""The report's closed-loop section from a summary as drivecast simulate writes it (the end to
end run is tests/simulation/test_report_section.py): versions that are not the report's, a
summary of another dataset, a figure gone missing."""

from __future__ import annotations

import json
import os

from training.closed_loop import PREFIX, results_dir, section
from training.registry import Registry

DATASET = "corrected-0123456789abcdef"
TABLE = ["| model | events |", "|---|---|", "| lstm_12:v0001 | 3 |", "| idm:v0004 | 3 |",
         "| zero:v0001 | 3 |"]  # fmt: skip


def _simulated(sims, dataset_id: str = DATASET, figures=("gap.png",)) -> str:
    folder = results_dir(str(sims), DATASET)
    os.makedirs(folder)
    for name in figures:
        with open(os.path.join(folder, name), "wb") as f:
            f.write(b"\x89PNG fake")
    summary = {"dataset_id": dataset_id, "origin": f"dataset {DATASET}'s test split",
               "events": 3, "seconds": 30.0, "table": TABLE, "pairs": [],
               "models": {"lstm_12:v0001": {}, "idm:v0004": {}, "zero:v0001": {}},
               "figures": {"gap.png": "gap", "ttc.png": "ttc"},
               "command": "drivecast simulate --model lstm_12", "created_at": "2026-01-01",
               "wall_s": 1.5}  # fmt: skip
    with open(os.path.join(folder, "summary.json"), "w") as f:
        json.dump(summary, f)
    return folder


def _section(tmp_path, sims, versions) -> str:
    out = tmp_path / "report"
    out.mkdir(exist_ok=True)
    meta = {"recipe": "corrected", "store": "/s"}
    return "\n".join(section(versions, meta, DATASET, Registry(str(tmp_path / "m")), None,
                             str(sims), str(out)))  # fmt: skip


def test_versions_other_than_the_reports_are_named_and_a_missing_figure_said(tmp_path):
    folder = _simulated(tmp_path / "sims")
    text = _section(tmp_path, tmp_path / "sims", {"lstm_12": "v0003", "idm": "v0002"})
    assert (
        "**Simulated: other versions than this report's**: lstm_12 v0001 (older; the "
        "report's: v0003), idm v0004 (newer; the report's: v0002)"
    ) in text
    assert "--model lstm_12:v0003 --model idm:v0002 --model zero:v0001 --dataset" in text
    assert "Simulated, not in this report's tables: zero:v0001." in text
    assert "\n".join(TABLE) in text and "2026-01-01 (a 1.5 s run)" in text
    assert f"![gap]({PREFIX}gap.png)" in text
    assert f"(ttc: {os.path.join(folder, 'ttc.png')} is missing.)" in text
    assert sorted(os.listdir(tmp_path / "report")) == [f"{PREFIX}gap.png"]


def test_a_summary_of_another_dataset_is_not_this_reports(tmp_path):
    _simulated(tmp_path / "sims", dataset_id="corrected-another")
    text = _section(tmp_path, tmp_path / "sims", {"persist": "v0001", "idm": "v0001"})
    assert text.splitlines()[2].startswith(f"No closed-loop results for dataset {DATASET} in ")
    assert "`drivecast simulate --model idm --model persist --dataset " in text
    assert "--store /s --models " in text
