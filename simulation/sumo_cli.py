"""``drivecast sumo``: a registered model drives vehicles inside SUMO (docs/simulation.md, "SUMO").

Without ``--sumocfg``, the generated scenario (simulation/sumo_scenario.py): a straight
single-lane road from ``netgenerate``, the platoon's scripted leader (simulation/platoon.py:
cruise, then each ``--perturbation``) and ``--platoon`` followers driven by the model, departing
from the model's own warm-up (``platoon.warm_up``: its settled gap and history, as ``drivecast
simulate --platoon`` starts). With ``--sumocfg FILE --vtype NAME``, a researcher's own
scenario: every vehicle of that vType is the model's, the others stay SUMO's.

Each scenario runs twice (simulation/sumo_loop.py): the model's vehicles in speed mode 32, then
the same scenario with SUMO's own IDM in their place. The command prints the table and writes
into ``--out``: SUMO's floating car data, collision record and warnings per run, the scenario's
files (generated), ``sumo.json`` and ``sumo.md`` (simulation/sumo_report.py).
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

from drivecast.errors import UsageError, positive_int
from feature_store.fsio import local_output_arg
from simulation.cli import (
    DEFAULT_MODELS,
    DEFAULT_STORE,
    ego_front_flag,
    finite,
    platoon_flags,
)
from simulation.platoon import DEFAULT_FOLLOWERS, DT_S, LEAD_IN_S, PERTURBATIONS, RUN_S, run_time_s
from training.cli import models_flag
from training.closed_loop import DEFAULT_SIMULATIONS

# The platoon's lead-in and run (simulation/platoon.py), one SUMO step per frame.
DEFAULT_STEPS = len(run_time_s())


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--model", required=True, metavar="NAME[:VERSION]|champion",
        help="the registered model that drives the vehicles (no default)")  # fmt: skip
    add("--store", default=DEFAULT_STORE,
        help="feature store, as simulate's (nothing here reads it; default: "
             "%(default)s)")  # fmt: skip
    models_flag(parser, DEFAULT_MODELS)
    add("--sumocfg", metavar="FILE",
        help="a SUMO configuration of your own, with --vtype (default: the generated platoon "
             "on a straight road)")  # fmt: skip
    add("--vtype", metavar="NAME",
        help="with --sumocfg: the vType whose vehicles the model drives (the others stay "
             "SUMO's)")  # fmt: skip
    add("--steps", type=positive_int, default=DEFAULT_STEPS, metavar="N",
        help=f"SUMO steps of {DT_S:g} s per run (default: %(default)s, the platoon's "
             f"{LEAD_IN_S:g} s cruise and {RUN_S:g} s run)")  # fmt: skip
    platoon_flags(parser, "the generated scenario's followers behind the scripted leader "
                          f"(default, and N when not given: {DEFAULT_FOLLOWERS})",
                  "the generated platoon's leader")  # fmt: skip
    ego_front_flag(parser)
    add("--out", default=os.path.join(DEFAULT_SIMULATIONS, "sumo"), type=local_output_arg,
        help="folder of SUMO's outputs and the figures (default: %(default)s)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from simulation.sumo_loop import ScenarioError
    from simulation.sumo_report import safety_lines
    from simulation.sumo_scenario import SumoMissing, sumo_home

    if (args.sumocfg is None) != (args.vtype is None):
        raise UsageError("--sumocfg and --vtype go together: the scenario and the vType the "
                         "model drives in it")  # fmt: skip
    if args.sumocfg and (args.platoon is not None or args.perturbation):
        raise UsageError("--platoon and --perturbation are the generated scenario's; a "
                         "--sumocfg scenario has its own vehicles")  # fmt: skip
    try:
        sumo_home()
    except SumoMissing as exc:
        raise UsageError(exc) from None
    os.makedirs(args.out, exist_ok=True)
    try:
        if args.sumocfg:
            report = _own_scenario(args)
        else:
            report = _platoons(args, _policy(args))
    except ScenarioError as exc:
        raise UsageError(exc) from None
    lines = safety_lines(report["runs"])
    print("\n".join(lines))
    with open(os.path.join(args.out, "sumo.md"), "w") as f:
        f.write("\n".join([report["title"], "", *lines, *report["detail"]]) + "\n")
    with open(os.path.join(args.out, "sumo.json"), "w") as f:
        json.dump(finite({k: v for k, v in report.items() if k != "detail"}), f, indent=1,
                  allow_nan=False)  # fmt: skip
    return 0


def _policy(args: argparse.Namespace):
    """The ``--model``'s Policy, loaded as ``drivecast simulate`` loads its models (the same
    refusals: unknown, malformed, a paper-recipe model, one that reads cameras)."""
    import torch

    from simulation.cli import load_models
    from simulation.policy import Policy

    _, (predictor,) = load_models(args.models_dir, args.store, [args.model])
    # A step's batch is a few vehicles: one thread is fastest (docs/simulation.md, "SUMO").
    torch.set_num_threads(1)
    return Policy(predictor)


def _settings(args, policy, backend: str) -> dict[str, Any]:
    from simulation import sumo_loop as sl

    return {"model": policy.label, "registry": args.models_dir, "steps": args.steps,
            "step_s": sl.STEP_S, "backend": backend, "speed_mode": sl.SPEED_MODE_OFF,
            "lookahead_m": sl.LOOKAHEAD_M, "ego_front_m": args.ego_front_m,
            "options": list(sl.OPTIONS)}  # fmt: skip


def _own_scenario(args) -> dict[str, Any]:
    """``--sumocfg``: the configuration checked (before the model is loaded), the policy's
    run, then SUMO-IDM's in its place."""
    from simulation.sumo_loop import PolicyDriver, probe, run_sumo
    from simulation.sumo_report import safety
    from simulation.sumo_scenario import write_idm_vtype

    cfg = os.path.abspath(args.sumocfg)
    loaded = probe(cfg, args.vtype, os.path.join(args.out, "load.log"))
    policy = _policy(args)
    ours = run_sumo(cfg, args.vtype, args.steps, os.path.join(args.out, "policy"),
                    PolicyDriver(policy, args.ego_front_m))  # fmt: skip
    if not ours.controlled:
        raise UsageError(f"no vehicle of vType {args.vtype!r} departed in {args.steps} steps of "
                         f"{args.sumocfg}")  # fmt: skip
    idm_file = os.path.join(args.out, "idm.add.xml")
    write_idm_vtype(idm_file, loaded.vtype_attributes)
    ref = run_sumo(cfg, args.vtype, args.steps, os.path.join(args.out, "idm"), None,
                   additional=[*loaded.additional_files, idm_file])  # fmt: skip
    name = os.path.basename(args.sumocfg)
    runs = [{"driver": r.label, "scenario": name, "safety": safety(r), "files": r.files}
            for r in (ours, ref)]  # fmt: skip
    settings = _settings(args, policy, ours.backend) | {"sumocfg": cfg, "vtype": args.vtype}
    return {"title": f"{policy.label} drives vType {args.vtype} of {args.sumocfg}, "
                     f"{args.steps} steps of {settings['step_s']:g} s; registry {args.models_dir}",
            "settings": settings, "runs": runs, "detail": []}  # fmt: skip


def _platoons(args, policy) -> dict[str, Any]:
    """The generated scenario: each driver's warm-up (the model's, ``platoon.warm_up``;
    SUMO-IDM's, in SUMO), its platoon departing from the gap it settled at, then per
    perturbation the policy's run and SUMO-IDM's."""
    import numpy as np

    from simulation import platoon as pl
    from simulation.cli import platoon_lines, warm_json, warm_text
    from simulation.figures import write_time_space
    from simulation.sumo_loop import IDM_LABEL, PolicyDriver, probe, run_sumo
    from simulation.sumo_report import as_platoon, safety
    from simulation.sumo_scenario import write_idm_vtype, write_platoon_scenario

    followers = args.platoon or DEFAULT_FOLLOWERS  # None: not given
    perturbations = list(dict.fromkeys(args.perturbation or PERTURBATIONS))
    folder = os.path.join(args.out, "scenario")
    time_s = pl.run_time_s(LEAD_IN_S, (args.steps - 1) * DT_S - LEAD_IN_S)
    leads = {p: pl.leader_speed(p, time_s) for p in perturbations}
    drive_m = max(float(np.sum(s) * DT_S) for s in leads.values())
    # The model's warm-up; from rest at the warm-up's start when it collided or failed there.
    warm = pl.warm_up(policy, args.ego_front_m)
    start = pl.Start.at_rest(policy.history) if warm.problem else warm.start
    ours = write_platoon_scenario(folder, "platoon", followers, float(start.gap[-1]),
                                  float(start.speed[-1]), drive_m)  # fmt: skip
    driver = PolicyDriver(policy, args.ego_front_m)
    history = driver.rows(start.speed, start.accel, start.gap, start.speed + start.rel_speed,
                          start.lead_accel)  # fmt: skip
    # SUMO-IDM's warm-up: one follower behind the cruising leader from the platoon's start gap.
    idm_file = os.path.join(folder, "idm.add.xml")
    write_idm_vtype(idm_file, probe(ours.sumocfg, ours.vtype,
                                    os.path.join(folder, "load.log")).vtype_attributes)  # fmt: skip
    warm_time = pl.run_time_s(pl.WARMUP_S, 0.0)
    one = write_platoon_scenario(folder, "idm_warmup", 1, pl.START_GAP_M, pl.CRUISE_MPS,
                                 pl.CRUISE_MPS * pl.WARMUP_S)  # fmt: skip
    cruise = pl.leader_speed(pl.CRUISE, warm_time)
    warmed = run_sumo(one.sumocfg, one.vtype, len(warm_time), os.path.join(folder, "idm_warmup"),
                      None, (one.leader, cruise), additional=[idm_file])  # fmt: skip
    idm_warm = pl.settle(as_platoon(warmed, one, pl.CRUISE, warm_time), 1, pl.WARMUP_S)
    theirs = write_platoon_scenario(folder, "idm", followers, idm_warm.gap_m,
                                    idm_warm.speed_mps, drive_m)  # fmt: skip
    heads = [f"{policy.label}: warm-up {warm_text(warm)}"
             + (" (the platoon starts at rest from the warm-up's start instead)"
                if warm.problem else ""),
             f"{IDM_LABEL}: warm-up in SUMO {warm_text(idm_warm)}"]  # fmt: skip
    print("\n".join(heads))
    runs, detail, backend = [], [], ""
    for name in perturbations:
        for scenario, w, drv in ((ours, warm, PolicyDriver(policy, args.ego_front_m, history)),
                                 (theirs, idm_warm, None)):  # fmt: skip
            who = "policy" if drv else "idm"
            r = run_sumo(scenario.sumocfg, scenario.vtype, args.steps,
                         os.path.join(args.out, f"{name}.{who}"), drv,
                         (scenario.leader, leads[name]),
                         additional=[] if drv else [idm_file])  # fmt: skip
            backend = r.backend
            p = as_platoon(r, scenario, name, time_s)
            s = pl.stability(p)
            stable, why = pl.verdict(w, p)
            figure = write_time_space(p, r.label, args.out, note=f"SUMO; string stable: {why}")
            runs.append({"driver": r.label, "scenario": name, "safety": safety(r),
                         "string_stable": stable, "verdict": why,
                         "largest_ratio": s.largest_ratio,
                         "peak_deviation_mps": s.peak_mps.tolist(),
                         "ratios": s.ratios.tolist(), "min_gap_m": s.min_gap_m.tolist(),
                         "figure": os.path.basename(figure), "files": r.files})  # fmt: skip
            detail += ["", f"### {r.label}, {name}: string stable: {why}", "", *platoon_lines(p)]
    settings = _settings(args, policy, backend) | {
        "followers": followers, "perturbations": perturbations, "cruise_mps": pl.CRUISE_MPS,
        "car_length_m": pl.CAR_LENGTH_M, "lead_in_s": LEAD_IN_S, "warmup_s": pl.WARMUP_S,
        "scenarios": {"policy": ours.sumocfg, "idm": theirs.sumocfg},
    }  # fmt: skip
    return {"title": f"{followers} followers behind a scripted leader in SUMO; "
                     f"{'; '.join(heads)}; registry {args.models_dir}",
            "settings": settings,
            "warmup": {policy.label: warm_json(warm), IDM_LABEL: warm_json(idm_warm)},
            "runs": runs, "detail": detail}  # fmt: skip
