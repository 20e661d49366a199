"""drivecast sumo against real SUMO (libsumo in-process, TraCI once): the generated road loads,
the policy's vehicles run in speed mode 32 and the model is fed getLeader's gap plus minGap,
one batched forward per step, SUMO's platoon is the platoon's (simulation/platoon.py), a car
that hits another becomes a wreck, TraCI gives what libsumo gives; end to end with the small
world's registry: zero behind a braking leader collides (a finding, exit 0) and SUMO's IDM does
not in the dip; each bad input is one line and exit 2.

SUMO comes with the ``[sumo]`` extra, which ``dev`` (CI) installs: where it is missing these
tests fail under CI and are skipped only outside it.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest

try:
    import libsumo  # noqa: F401
    import sumo  # noqa: F401
except ImportError:
    if os.environ.get("CI"):
        raise  # CI installs .[dev], which has the sumo extra: a missing SUMO is a failure there
    pytest.skip("SUMO is not installed: pip install 'drivecast[sumo]'", allow_module_level=True)

from drivecast.cli import main
from simulation import platoon as pl
from simulation.policy import GAP, Policy
from simulation.sumo_loop import LOOKAHEAD_M, SPEED_MODE_OFF, PolicyDriver, probe, run_sumo
from simulation.sumo_scenario import (
    CAR,
    IDM_VTYPE,
    PLATOON_VTYPE,
    ROAD_EDGE,
    write_platoon_scenario,
)
from tests.simulation.test_platoon import EGO_FRONT_M, Stub, follow

STEPS = 200  # 20 s: 5 s of cruise, 15 s of the perturbation


def _scenario(tmp_path, followers=2, gap=pl.START_GAP_M):
    return write_platoon_scenario(str(tmp_path), "p", followers, gap, pl.CRUISE_MPS,
                                  pl.CRUISE_MPS * STEPS * pl.DT_S)  # fmt: skip


def _leader(name="dip", steps=STEPS):
    return pl.leader_speed(name, pl.run_time_s(pl.LEAD_IN_S, (steps - 1) * pl.DT_S - pl.LEAD_IN_S))


class Recording:
    """A Policy that keeps the last window's front_gap_m column of each step."""

    def __init__(self, policy: Policy):
        self.policy = policy
        self.gaps: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def window(self, columns, *fill):
        self.gaps.append(np.array(columns[GAP][:, -1]))
        return self.policy.window(columns, *fill)


class Checking(PolicyDriver):
    """The driver, with SUMO's own getLeader + minGap read beside every step it drives."""

    expected: list[np.ndarray]

    def act(self, state, dt):
        import libsumo as sim

        self.expected = getattr(self, "expected", [])
        row = []
        for veh in state.vehicles:
            leader, dist = sim.vehicle.getLeader(veh, LOOKAHEAD_M)
            row.append(dist + sim.vehicle.getMinGap(veh) if leader else np.nan)
        self.expected.append(np.array(row))
        return super().act(state, dt)


def test_the_generated_road_loads(tmp_path):
    sc = _scenario(tmp_path)
    net = ET.parse(tmp_path / "p.net.xml").getroot()
    lanes = [lane for e in net.iter("edge") if e.get("id") == ROAD_EDGE for lane in e]
    assert len(lanes) == 1 and float(lanes[0].get("length")) > pl.CRUISE_MPS * STEPS * pl.DT_S
    loaded = probe(sc.sumocfg, sc.vtype, str(tmp_path / "load.log"))
    assert loaded.vtype_attributes["length"] == CAR["length"] == f"{pl.CAR_LENGTH_M:g}"
    assert loaded.additional_files == []


@pytest.mark.slow  # about a second of CPU
def test_speed_mode_32_and_the_gap_is_getleader_plus_mingap_in_one_forward(tmp_path):
    stub = Stub(follow)
    policy = Recording(Policy(stub))
    driver = Checking(policy, EGO_FRONT_M)
    sc = _scenario(tmp_path, followers=3)
    run = run_sumo(sc.sumocfg, sc.vtype, STEPS, str(tmp_path / "run"), driver,
                   (sc.leader, _leader()))  # fmt: skip
    assert run.backend == "libsumo" and run.controlled == ["f1", "f2", "f3"]
    assert all(run.tracks[v].speed_mode == SPEED_MODE_OFF for v in run.controlled)
    fed = np.stack(policy.gaps) - EGO_FRONT_M  # (steps, vehicles) the model's gap, bumper
    expected = np.stack(driver.expected)
    assert fed.shape == (STEPS, 3) and np.all(np.isfinite(expected))
    np.testing.assert_allclose(fed, expected, rtol=0, atol=1e-9)
    assert stub.calls == [3] * STEPS  # every vehicle in one batched forward, every step
    assert not run.collisions and not run.failures
    # The leader is its script; the gap moved (the dip reached the followers).
    np.testing.assert_allclose(run.tracks["leader"].speed_mps, _leader()[:STEPS], atol=1e-9)
    assert np.ptp(expected[:, 2]) > 1.0


def test_sumos_platoon_is_the_platoons(tmp_path):
    """The same model, start and leader as simulate --platoon's numpy platoon: the same
    speeds (SUMO's ballistic update is the platoon's trapezoid)."""
    policy = Policy(Stub(follow))
    start = pl.Start.at_rest(policy.history)
    time_s = pl.run_time_s(pl.LEAD_IN_S, (STEPS - 1) * pl.DT_S - pl.LEAD_IN_S)
    (ref,) = pl.drive(policy, ["dip"], 2, start, EGO_FRONT_M, time_s)
    driver = PolicyDriver(policy, EGO_FRONT_M)
    history = driver.rows(start.speed, start.accel, start.gap, start.speed + start.rel_speed,
                          start.lead_accel)  # fmt: skip
    sc = _scenario(tmp_path)
    run = run_sumo(sc.sumocfg, sc.vtype, STEPS, str(tmp_path / "run"),
                   PolicyDriver(policy, EGO_FRONT_M, history), (sc.leader, _leader()))  # fmt: skip
    for i, veh in enumerate(["leader", "f1", "f2"]):
        np.testing.assert_allclose(run.tracks[veh].speed_mps, ref.speed_mps[i], atol=1e-4)
    np.testing.assert_allclose(run.tracks["f2"].gap_m, ref.gap_m[1], atol=1e-3)


def test_a_car_that_hits_another_is_counted_once_and_stays_where_it_hit(tmp_path):
    sc = _scenario(tmp_path, followers=1, gap=10.0)
    run = run_sumo(sc.sumocfg, sc.vtype, STEPS, str(tmp_path / "run"),
                   PolicyDriver(Policy(Stub(lambda xs: np.zeros(len(xs)))), EGO_FRONT_M),
                   (sc.leader, _leader("brake")))  # fmt: skip
    assert [(c.collider, c.victim) for c in run.collisions] == [("f1", "leader")]
    c = run.collisions[0]
    assert c.step < STEPS - 10 and c.collider_speed_mps == pytest.approx(pl.CRUISE_MPS)
    fcd = ET.parse(run.files["fcd"]).getroot()
    after = [float(v.get("pos")) for t in fcd.iter("timestep") if float(t.get("time")) > c.time_s
             for v in t.iter("vehicle") if v.get("id") == "f1"]  # fmt: skip
    assert len(after) > 5 and max(after) - min(after) < 1e-6  # the wreck does not move
    assert ET.parse(run.files["collisions"]).getroot().find("collision") is not None


@pytest.mark.slow  # starts a SUMO process and talks to it over a socket
def test_traci_drives_as_libsumo_does(tmp_path):
    policy = Policy(Stub(follow))
    sc = _scenario(tmp_path)
    runs = [run_sumo(sc.sumocfg, sc.vtype, 60, str(tmp_path / b), PolicyDriver(policy, EGO_FRONT_M),
                     (sc.leader, _leader()), backend=b) for b in ("libsumo", "traci")]  # fmt: skip
    assert [r.backend for r in runs] == ["libsumo", "traci"]
    for veh in ("f1", "f2"):
        np.testing.assert_allclose(runs[1].tracks[veh].speed_mps, runs[0].tracks[veh].speed_mps,
                                   atol=1e-9)  # fmt: skip


def _argv(models, out, *more):
    return ["sumo", "--models", str(models), "--out", str(out), *more]


@pytest.mark.slow
def test_zero_hits_the_braking_leader_and_sumos_idm_does_not(sim_store, sim_models, tmp_path,
                                                             capsys):  # fmt: skip
    argv = _argv(sim_models, tmp_path, "--store", sim_store, "--model", "zero", "--platoon",
                 "2", "--perturbation", "brake", "--perturbation", "dip", "--steps",
                 str(STEPS))  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    print(out)  # the table, for the report
    summary = json.loads((tmp_path / "sumo.json").read_text())
    runs = {(r["driver"], r["scenario"]): r for r in summary["runs"]}
    zero = runs[("zero:v0001", "brake")]
    assert zero["safety"]["collisions"] >= 1 and zero["string_stable"] is False
    assert ("f1", "leader") in [(c["collider"], c["victim"]) for c in
                                zero["safety"]["collision_list"]]  # fmt: skip
    for name in ("dip", "brake"):
        assert runs[("sumo-idm", name)]["safety"]["collisions"] == 0
    assert summary["settings"]["speed_mode"] == 32 and summary["settings"]["step_s"] == 0.1
    # SUMO's own outputs beside drivecast's: the IDM run's cars are SUMO-IDM's vType from their
    # first move (switched in the step they departed in, where SUMO does not move them).
    steps = ET.parse(tmp_path / "dip.idm.fcd.xml").getroot().findall("timestep")
    assert len(steps) == STEPS
    assert {v.get("type") for t in steps[1:] for v in t.iter("vehicle")} == {"leader", IDM_VTYPE}
    assert ET.parse(tmp_path / "brake.policy.fcd.xml").getroot().find("timestep") is not None
    for name in ("sumo.md", "timespace_zero-v0001_brake.png", "scenario/platoon.sumocfg"):
        assert (tmp_path / name).exists(), name


@pytest.mark.slow
@pytest.mark.parametrize(("model", "message"), [
    ("no_such_model", "no_such_model"),
    ("nn", "cannot be served online: its recipe 'paper'"),  # the paper recipe's
])  # fmt: skip
def test_a_model_that_cannot_drive_is_one_line_and_exit_2(sim_store, sim_models, tmp_path,
                                                         capsys, model, message):  # fmt: skip
    code = main(_argv(sim_models, tmp_path, "--store", sim_store, "--model", model))
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("drivecast sumo: ") and err.count("\n") == 1, err
    assert message in err


@pytest.mark.slow
def test_a_vtype_no_vehicle_has_is_one_line_and_exit_2(sim_store, sim_models, tmp_path, capsys):
    sc = _scenario(tmp_path / "own")
    routes = tmp_path / "own" / "p.rou.xml"
    routes.write_text(routes.read_text().replace("<routes>", '<routes>\n    <vType id="bus"/>'))
    code = main(_argv(sim_models, tmp_path / "out", "--store", sim_store, "--model", "zero",
                      "--sumocfg", sc.sumocfg, "--vtype", "bus", "--steps", "20"))  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith("drivecast sumo: no vehicle of vType 'bus' departed in 20 steps")


def test_without_sumo_the_command_names_the_extra(tmp_path, capsys, monkeypatch):
    from simulation import sumo_scenario

    def missing():
        raise sumo_scenario.SumoMissing(f"SUMO is not installed: {sumo_scenario.INSTALL}")

    monkeypatch.setattr(sumo_scenario, "sumo_home", missing)
    code = main(_argv(tmp_path / "no_registry", tmp_path / "out", "--model", "zero"))
    err = capsys.readouterr().err
    assert code == 2 and err == "drivecast sumo: SUMO is not installed: pip install " \
                                "'drivecast[sumo]'\n", err  # fmt: skip


@pytest.mark.parametrize(("case", "message"), [
    ("garbage", "does not load: invalid document structure"),
    ("no_net", "does not load: File "),
    ("missing", "does not load: Could not access configuration"),
    ("no_vtype", "has no vType 'truck' (its vTypes: ['drivecast', 'leader'])"),
    ("no_cfg_vtype", "--sumocfg and --vtype go together"),
    ("platoon_too", "--platoon and --perturbation are the generated scenario's"),
])  # fmt: skip
def test_a_bad_sumo_configuration_is_one_line_and_exit_2(tmp_path, capsys, case, message):
    """Checked before any model is loaded: the registry here does not even exist."""
    sc = _scenario(tmp_path / "ok")
    cfg = tmp_path / f"{case}.sumocfg"
    cfg.write_text({"garbage": "not xml\n",
                    "no_net": '<configuration><input><net-file value="none.net.xml"/></input>'
                              "</configuration>\n"}.get(case, ""))  # fmt: skip
    more = {"missing": ["--sumocfg", str(tmp_path / "none.sumocfg"), "--vtype", "car"],
            "no_vtype": ["--sumocfg", sc.sumocfg, "--vtype", "truck"],
            "no_cfg_vtype": ["--sumocfg", sc.sumocfg],
            "platoon_too": ["--sumocfg", sc.sumocfg, "--vtype", PLATOON_VTYPE, "--platoon", "3"],
            }.get(case, ["--sumocfg", str(cfg), "--vtype", "car"])  # fmt: skip
    code = main(_argv(tmp_path / "no_registry", tmp_path / "out", "--model", "zero", *more))
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("drivecast sumo: ") and err.count("\n") == 1, err
    assert message in err
