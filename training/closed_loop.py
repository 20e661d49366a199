"""The report's closed-loop section: ``drivecast simulate``'s results, found by dataset id.

``drivecast simulate`` (simulation/cli.py, a layer above this package) writes each replay's
results into ``<simulations>/<dataset id>/`` (``results_dir``: this module owns the rule, so
the writer and the report find the same folder), ``summary.json`` last. The report reads that
summary and never recomputes a figure: the replay table and its paired differences are the
markdown lines simulate printed (``table``, ``pairs``), the figures are the files it names
(``figures``: file -> title), copied into the report's folder as ``closed_loop_<file>``. The
summary's keys read here: ``dataset_id``, ``models`` (``NAME:VERSION`` -> figures),
``events``, ``seconds``, ``origin``, ``table``, ``pairs``, ``figures``, ``command``,
``created_at``, ``wall_s``.

A newer replay of the same dataset replaces the folder's files, so the section shows the
latest one; when its model versions are not the report's, the section says which. Without
results for the report's dataset the section is one line: the command that writes them.
Nothing here writes the store or the simulations folder.
"""

from __future__ import annotations

import glob
import os
import shlex
import shutil
from typing import Any

from feature_store.fsio import read_json
from feature_store.recipes import RECIPES
from training.registry import DEFAULT_ROOT, Registry, parse_ref

DEFAULT_SIMULATIONS = os.path.join("data", "simulations")
SUMMARY = "summary.json"
PREFIX = "closed_loop_"  # the copied figures' names in the report's folder
HEADING = "## Closed loop (drivecast simulate)"
# The hint's models: the reference set of docs/simulation.md, those the report has.
SUGGESTED = ("lstm_12", "idm", "persist")


def results_dir(simulations: str, dataset_id: str) -> str:
    """Where ``drivecast simulate`` keeps its latest results on ``dataset_id``."""
    return os.path.join(simulations, dataset_id)


def load_summary(simulations: str, dataset_id: str) -> dict[str, Any] | None:
    """The summary of the latest replay on ``dataset_id`` (None: none there, or another
    dataset's)."""
    path = os.path.join(results_dir(simulations, dataset_id), SUMMARY)
    if not os.path.isfile(path):
        return None
    summary = read_json(path)
    return summary if summary.get("dataset_id") == dataset_id else None


def simulate_command(
    models: list[str], dataset_id: str, registry: Registry, store: str | None, simulations: str
) -> str:
    """The ``drivecast simulate`` line that replays ``models`` on ``dataset_id`` into
    ``simulations``, for the report's registry and store (each flag named only when needed)."""
    words = ["drivecast", "simulate", *[w for m in models for w in ("--model", m)],
             "--dataset", dataset_id]  # fmt: skip
    if store:
        words += ["--store", store]
    if os.path.abspath(registry.root) != os.path.abspath(DEFAULT_ROOT):
        words += ["--models", registry.root]
    if os.path.abspath(simulations) != os.path.abspath(DEFAULT_SIMULATIONS):
        words += ["--simulations", simulations]
    return shlex.join(words)


def section(
    versions: dict[str, str],
    meta: dict[str, Any],
    dataset_id: str,
    registry: Registry,
    store: str | None,
    simulations: str,
    out_dir: str,
) -> list[str]:
    """The report's closed-loop section for the models ``versions`` (name -> the report's
    version) of ``dataset_id``; ``meta`` one of their metadata (its recipe and store). Copies
    the latest replay's figures into ``out_dir`` (an earlier report's copies removed first)."""
    for stale in glob.glob(os.path.join(out_dir, PREFIX + "*")):
        os.remove(stale)
    store = store or meta.get("store")
    summary = load_summary(simulations, dataset_id)
    if summary is None:
        return [HEADING, "", _hint(versions, meta, dataset_id, registry, store, simulations), ""]
    folder = results_dir(simulations, dataset_id)
    when = summary.get("created_at") or "an unrecorded time"
    wall = summary.get("wall_s")
    ran = f"at {when}" + (f" (a {wall:.1f} s run)" if wall is not None else "")
    command = summary.get("command")
    lines = [
        HEADING,
        "",
        f"Closed-loop replays (docs/simulation.md): each model drives the follower behind the "
        f"logged leader of every car-following event of {summary['origin']}, on its own "
        f"simulated history: {summary['events']} events, {summary['seconds']:.1f} s. "
        "Intervals: 95 % event bootstrap; an order is stated only where the paired "
        f"difference's interval excludes zero. From {os.path.join(folder, SUMMARY)}, written "
        + (f"{ran} by" if command else f"{ran}."),
        "",
    ]
    if command:
        lines += ["```", command, "```", ""]
    lines += [*_versions_note(summary, versions, dataset_id, registry, store, simulations), ""]
    lines += [*summary["table"], ""]
    if summary.get("pairs"):
        lines += ["Paired differences:", "", *[f"- {p}" for p in summary["pairs"]], ""]
    for name, title in summary.get("figures", {}).items():
        src = os.path.join(folder, name)
        if not os.path.isfile(src):
            lines += [f"({title}: {src} is missing.)", ""]
            continue
        shutil.copyfile(src, os.path.join(out_dir, PREFIX + name))
        lines += [f"![{title}]({PREFIX + name})", ""]
    return lines


def _hint(versions, meta, dataset_id, registry, store, simulations) -> str:
    """The one line of a report without closed-loop results for its dataset."""
    where = f"No closed-loop results for dataset {dataset_id} in {simulations}"
    recipe = RECIPES.get(meta.get("recipe", ""))
    if recipe is not None and not recipe.causal:  # simulate refuses them (training/servable.py)
        return (
            f"{where}: the models of recipe {recipe.name!r} cannot drive a replay (its "
            "smoothing reads frames after the one predicted); simulate a causal recipe's "
            "models, e.g. corrected."
        )
    models = [m for m in SUGGESTED if m in versions] or ["NAME"]
    command = simulate_command(models, dataset_id, registry, store, simulations)
    return f"{where}: `{command}` writes them."


def _versions_note(summary, versions, dataset_id, registry, store, simulations) -> list[str]:
    """Whether the versions simulated are the report's, and which are not (older or newer)."""
    refs = [parse_ref(label) for label in summary["models"]]
    other = [r for r in refs if r.name in versions and r.version != versions[r.name]]
    absent = [str(r) for r in refs if r.name not in versions]
    lines = []
    if other:
        ages = {r: "older" if int(r.version[1:]) < int(versions[r.name][1:]) else "newer"
                for r in other}  # fmt: skip
        one_age = len(set(ages.values())) == 1
        named = ", ".join(
            f"{r.name} {r.version} ({'' if one_age else ages[r] + '; '}the report's: "
            f"{versions[r.name]})" for r in other
        )  # fmt: skip
        # Every model again (the folder keeps the latest replay only), at the report's versions.
        again = [f"{r.name}:{versions[r.name]}" if r.name in versions else str(r) for r in refs]
        rerun = simulate_command(again, dataset_id, registry, store, simulations)
        lines.append(
            f"**Simulated: {next(iter(ages.values())) if one_age else 'other'} versions than "
            f"this report's**: {named}. The figures below are theirs; `{rerun}` replays the "
            "report's."
        )
    if absent:
        lines.append(f"Simulated, not in this report's tables: {', '.join(absent)}.")
    if not other:
        lines.append("The versions simulated are this report's.")
    return lines
