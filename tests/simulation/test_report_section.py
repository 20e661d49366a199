"""``drivecast report``'s closed-loop section after a real ``drivecast simulate`` on the small
world: the replay table and paired differences as simulate wrote them, its three figures
copied, the command and its time; the simulated versions named when the report's are newer;
the one-line hint without results; and the report writes neither the store nor the results."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from drivecast.cli import main
from tests.simulation.conftest import MIN_EVENT_S
from training.closed_loop import HEADING, PREFIX

pytestmark = pytest.mark.slow
MODELS = ("idm", "persist", "lstm_12")
FIGURES = ("gap.png", "spacing_error.png", "ttc.png")


def _tree(root: str) -> dict[str, tuple[int, int]]:
    """Every file under ``root``: (size, mtime ns)."""
    out = {}
    for folder, _, files in os.walk(root):
        for name in files:
            st = os.stat(os.path.join(folder, name))
            out[os.path.join(folder, name)] = (st.st_size, st.st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def simulated(sim_store, sim_models, tmp_path_factory):
    """``(simulations folder, summary)`` of one replay of MODELS (no rollouts written)."""
    sims = tmp_path_factory.mktemp("simulations")
    argv = ["simulate", "--store", sim_store, "--models", sim_models, "--simulations", str(sims),
            "--min-event-s", str(MIN_EVENT_S), "--no-store"]  # fmt: skip
    for m in MODELS:
        argv += ["--model", m]
    assert main(argv) == 0
    (path,) = sims.glob("*/summary.json")
    return str(sims), json.loads(path.read_text())


def _report(models, out, sims, *more) -> str:
    assert main(["report", "--models", models, "--out", str(out), "--simulations", sims,
                 *more]) == 0  # fmt: skip
    text = (out / "report.md").read_text()
    return text.split(HEADING)[1].split("\n## ")[0]


def test_the_section_shows_the_table_and_figures_simulate_wrote(sim_store, sim_models, simulated,
                                                                tmp_path):  # fmt: skip
    sims, summary = simulated
    store_before, sims_before = _tree(sim_store), _tree(sims)
    out = tmp_path / "report"
    section = _report(sim_models, out, sims, "--store", sim_store, "--dataset",
                      summary["dataset_id"])  # fmt: skip
    print(section)  # the section, for the report
    assert "\n".join(summary["table"]) in section  # the table as simulate wrote it
    assert all(f"- {p}" in section for p in summary["pairs"]) and summary["pairs"]
    assert summary["command"] in section and summary["created_at"] in section
    assert f"{summary['events']} events" in section
    assert "The versions simulated are this report's." in section
    for name in FIGURES:
        assert f"]({PREFIX}{name})" in section
        assert (out / f"{PREFIX}{name}").read_bytes() == (
            open(os.path.join(sims, summary["dataset_id"], name), "rb").read()
        )
    assert _tree(sim_store) == store_before  # the report never writes the store
    assert _tree(sims) == sims_before  # nor the results it reads


def test_older_simulated_versions_are_named(sim_store, sim_models, simulated, tmp_path):
    from tests.training.conftest import quick_options
    from training.session import TrainingSession

    sims, summary = simulated
    models = tmp_path / "models"
    shutil.copytree(sim_models, models)
    cfg = quick_options(sim_store, tmp_path, recipe="corrected")
    (entry,) = TrainingSession(cfg).train_all(("persist",))
    assert entry.version == "v0002" and entry.meta()["dataset_id"] == summary["dataset_id"]
    section = _report(str(models), tmp_path / "report", sims, "--dataset", summary["dataset_id"])
    assert "**Simulated: older versions than this report's**: persist v0001 (the report's: " \
           "v0002)" in section  # fmt: skip
    assert "--model persist:v0002" in section  # the command that replays the report's
    assert "The versions simulated are this report's." not in section


def test_without_results_the_section_is_one_line(sim_models, simulated, tmp_path):
    sims, summary = simulated
    out = tmp_path / "report"
    _report(sim_models, out, sims, "--dataset", summary["dataset_id"])
    assert (out / f"{PREFIX}gap.png").exists()
    section = _report(sim_models, out, str(tmp_path / "none"), "--dataset",
                      summary["dataset_id"])  # fmt: skip
    body = [line for line in section.splitlines() if line.strip()]
    assert len(body) == 1, section
    assert body[0].startswith(f"No closed-loop results for dataset {summary['dataset_id']} in ")
    assert "`drivecast simulate --model lstm_12 --model idm --model persist --dataset " in body[0]
    assert not list(out.glob(PREFIX + "*"))  # the earlier report's copies are gone
    assert not (tmp_path / "none").exists()


def test_a_report_of_another_dataset_does_not_show_these_results(sim_models, simulated,
                                                                 tmp_path):  # fmt: skip
    """The newest trained model is the paper recipe's nn: its dataset has no replay, and its
    models cannot drive one."""
    sims, summary = simulated
    section = _report(sim_models, tmp_path / "report", sims)
    body = [line for line in section.splitlines() if line.strip()]
    assert len(body) == 1 and "cannot drive a replay" in body[0], section
    assert summary["dataset_id"] not in body[0]
