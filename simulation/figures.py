"""The replay's figures, written into the replay's results folder (PNG, matplotlib Agg):

- ``gap.png``: simulated bumper-to-bumper gap against the logged one over time, one panel per
  event for the first ``N_EVENTS`` events, one line per model;
- ``spacing_error.png``: simulated minus logged gap against time since the follower's start,
  every event, one colour per model (how the error compounds);
- ``ttc.png``: histogram of the steps' time-to-collision under ``TTC_MAX_S`` per model and for
  the log, the 1.5 s threshold marked.

A platoon run (``drivecast simulate --platoon``) gets its time-space diagram,
``timespace_<model>-<version>_<perturbation>.png`` (``write_time_space``): position against
time, one line per vehicle (the leader's black-edged), coloured by speed, the perturbation's
start dashed and each collision marked.
"""

from __future__ import annotations

import os

import numpy as np

from simulation.metrics import TTC_THRESHOLD_S, ttc_s
from simulation.platoon import CRUISE_MPS, Platoon
from simulation.replay import Rollout
from training.figures import pyplot

N_EVENTS = 4
TTC_MAX_S = 10.0
# Each figure's file and what it shows (its title in drivecast report's closed-loop section).
TITLES = {
    "gap.png": f"simulated against logged gap, the first {N_EVENTS} events",
    "spacing_error.png": "spacing error (simulated minus logged gap) against time, every event",
    "ttc.png": "time-to-collision per model and for the log, the "
    f"{TTC_THRESHOLD_S:g} s threshold marked",
}


def _time_s(r: Rollout) -> np.ndarray:
    return (r.timestamp_micros - r.timestamp_micros[0]) * 1e-6


def write_figures(by_model: dict[str, list[Rollout]], out_dir: str) -> list[str]:
    """The three figures of ``by_model`` (label → rollouts, the same events in the same order
    for every model) into ``out_dir``; their paths."""
    plt = pyplot()
    labels = list(by_model)
    first = by_model[labels[0]]
    paths = []

    n = min(N_EVENTS, len(first))
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.4 * n), squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        r0 = max((by_model[label][i] for label in labels), key=lambda r: r.steps)
        ax.plot(_time_s(r0), r0.logged_gap_m, color="black", lw=1.5, label="log")
        for label in labels:
            r = by_model[label][i]
            ax.plot(_time_s(r), r.gap_m, lw=1.2, label=label)
        ax.axhline(0, color="red", lw=0.8)
        ax.set_ylabel("gap (m)")
        ax.set_title(f"event {i}: {r0.event.segment[:24]}…", fontsize=9)
    axes[-1, 0].set_xlabel("time since the follower's start (s)")
    axes[0, 0].legend(fontsize=8, ncol=len(labels) + 1)
    paths.append(_save(fig, out_dir, "gap.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    for k, label in enumerate(labels):
        colour = f"C{k}"
        for j, r in enumerate(by_model[label]):
            ax.plot(_time_s(r), r.gap_m - r.logged_gap_m, color=colour, lw=0.8, alpha=0.7,
                    label=label if j == 0 else None)  # fmt: skip
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xlabel("time since the follower's start (s)")
    ax.set_ylabel("simulated - logged gap (m)")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out_dir, "spacing_error.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    bins = np.linspace(0, TTC_MAX_S, 41)
    # The log over each event's longest rollout (a collision or a failure cuts one short).
    longest = [max(rs, key=lambda r: r.steps) for rs in zip(*by_model.values(), strict=True)]
    log = np.concatenate([ttc_s(r.logged_gap_m[1:], r.logged_speed_mps[1:],
                                r.leader_speed_mps[1:]) for r in longest])  # fmt: skip
    ax.hist(log[log < TTC_MAX_S], bins=bins, histtype="step", color="black", lw=1.5, label="log")
    for label in labels:
        ttc = np.concatenate([ttc_s(r.gap_m[1:], r.speed_mps[1:], r.leader_speed_mps[1:])
                              for r in by_model[label]])  # fmt: skip
        ax.hist(ttc[ttc < TTC_MAX_S], bins=bins, histtype="step", lw=1.2, label=label)
    ax.axvline(TTC_THRESHOLD_S, color="red", lw=0.8)
    ax.set_xlabel(f"time-to-collision while closing (s, under {TTC_MAX_S:g})")
    ax.set_ylabel("steps")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out_dir, "ttc.png"))
    return paths


def time_space_name(label: str, perturbation: str) -> str:
    """The file name of ``label``'s (``NAME:VERSION``) time-space diagram."""
    return f"timespace_{label.replace(':', '-')}_{perturbation}.png"


def write_time_space(p: Platoon, label: str, out_dir: str, note: str = "") -> str:
    """``p``'s time-space diagram (module docstring) into ``out_dir``; its path. ``note``:
    a line under the title (the warm-up's state, the verdict)."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 5))
    top = max(2 * CRUISE_MPS, float(np.nanmax(p.speed_mps)))
    norm = Normalize(0.0, top)
    for i in range(p.followers + 1):
        keep = ~np.isnan(p.position_m[i])
        pts = np.stack([p.time_s[keep], p.position_m[i][keep]], axis=1)
        if i == 0:  # the leader: a black edge under its colours
            ax.plot(pts[:, 0], pts[:, 1], color="black", lw=3.2)
        segs = LineCollection(np.stack([pts[:-1], pts[1:]], axis=1), cmap="viridis", norm=norm,
                              lw=1.6)  # fmt: skip
        segs.set_array(p.speed_mps[i][keep][:-1])
        ax.add_collection(segs)
        if i and p.collided[i - 1]:
            ax.plot(*pts[-1], marker="x", color="red", ms=9, mew=2,
                    label="collision" if not p.collided[: i - 1].any() else None)  # fmt: skip
    ax.axvline(0, color="grey", ls="--", lw=0.8)
    ax.autoscale_view()
    fig.colorbar(segs, ax=ax, label="speed (m/s)")
    ax.set_xlabel("time since the perturbation's start (s)")
    ax.set_ylabel("position (m, front bumper)")
    ax.set_title(f"{label}, {p.perturbation}: leader + {p.followers} followers"
                 + (f"\n{note}" if note else ""), fontsize=9)  # fmt: skip
    if p.collided.any():
        ax.legend(fontsize=8, loc="upper left")
    return _save(fig, out_dir, time_space_name(label, p.perturbation))


def _save(fig, out_dir: str, name: str) -> str:
    path = os.path.join(out_dir, name)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    pyplot().close(fig)
    return path
