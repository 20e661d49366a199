"""SUMO stepped from drivecast: a registered model drives every vehicle of one vType.

``run_sumo`` starts SUMO on a ``.sumocfg`` in-process through libsumo (no socket), or through
TraCI where libsumo is not installed, with drivecast's options on top of the configuration's:
a step of ``STEP_S`` (the models' 10 Hz), the ballistic position update (position advances by
the mean of the step's start and end speeds, the replay's trapezoid), collisions detected at a
bumper-to-bumper gap below 0 (``--collision.mingap-factor 0``) and only reported
(``--collision.action warn``: the cars drive on), SUMO's floating car data (``--fcd-output``,
with accelerations), its collision record and its warnings written to files.

Each step, after SUMO's:

1. vehicles that departed are registered: of the controlled vType, they are the run's
   (``PolicyDriver``: speed mode 32, all of SUMO's checks off, so that a collision is the
   policy's; the IDM reference: switched to the reference vType, SUMO drives them); the
   scripted leader, when there is one, is set to speed mode 32 too;
2. every controlled vehicle's state is read: speed, last step's acceleration, and its leader
   within ``LOOKAHEAD_M`` (the corrected front-car detector's range): the bumper-to-bumper gap
   is ``getLeader``'s distance plus the vehicle's minGap (getLeader measures from the front
   bumper plus minGap), the leader's speed and acceleration;
3. collisions new this step (a collider and victim pair first seen) are recorded, and a
   controlled vehicle that drove into another is a wreck: no longer driven, it stops where it
   hit (speed 0, speed mode 32) and stays there for the cars behind, as a platoon's collided
   follower does (simulation/platoon.py); without that, ``warn`` lets it drive on through the
   victim and every gap around it stops meaning anything;
4. the driver returns the speed each of its vehicles reaches at the end of the next step, set
   with ``vehicle.setSpeed`` (the policy: all vehicles in one batched forward); a vehicle whose
   model returned a non-finite acceleration is a failure and handed back to SUMO;
5. the scripted leader is set to its next speed.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import warnings
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from feature_store.front_car import DEFAULT_CORRIDOR_RANGE_M
from simulation.policy import ACCEL, GAP, LEAD_ACCEL, REL_SPEED, SPEED, Policy
from simulation.sumo_scenario import IDM_VTYPE, binary

STEP_S = 0.1
LOOKAHEAD_M = DEFAULT_CORRIDOR_RANGE_M
FOUND = "front_found"
IDM_LABEL = "sumo-idm"  # the reference run's driver
SPEED_MODE_OFF = 32  # every check off (bits 0-4 clear); bit 5: right of way inside junctions
SPEED_MODE_SUMO = 31  # SUMO's default: every check on
# The options drivecast puts on top of every configuration (module docstring).
OPTIONS = ("--step-length", f"{STEP_S:g}", "--step-method.ballistic", "true",
           "--collision.action", "warn", "--collision.mingap-factor", "0",
           "--fcd-output.acceleration", "true", "--no-step-log", "true",
           "--no-warnings", "true", "--duration-log.disable", "true")  # fmt: skip


class ScenarioError(ValueError):
    """A configuration SUMO does not load, or a vType it does not have (one line: the user's)."""


@dataclass
class Track:
    """One vehicle's recorded steps, each list one value per step it was in the network:
    ``step`` (after SUMO's step ``step``), ``position_m`` (front bumper along its lane),
    ``speed_mps``, ``accel_mps2`` (over the last step), ``gap_m`` (bumper to bumper; NaN with
    no leader within LOOKAHEAD_M), ``leader`` (its id, "" for none), ``leader_speed_mps`` (NaN
    for none); ``speed_mode``: the speed mode SUMO reported at its last step."""

    vehicle: str
    step: list[int] = field(default_factory=list)
    position_m: list[float] = field(default_factory=list)
    speed_mps: list[float] = field(default_factory=list)
    accel_mps2: list[float] = field(default_factory=list)
    gap_m: list[float] = field(default_factory=list)
    leader: list[str] = field(default_factory=list)
    leader_speed_mps: list[float] = field(default_factory=list)
    speed_mode: int = -1

    def array(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), dtype=np.float64)


@dataclass(frozen=True)
class Collision:
    """A collision first seen at step ``step`` (SUMO's time ``time_s``, its floating car data's
    timestep): ``collider`` drove into ``victim``."""

    step: int
    time_s: float
    collider: str
    victim: str
    collider_speed_mps: float
    victim_speed_mps: float


@dataclass
class SumoRun:
    """What one run recorded: ``tracks`` of every controlled vehicle and of the scripted
    leader, in departure order; ``controlled``: the controlled vehicles' ids; the collisions;
    the failures (vehicles handed back to SUMO after a non-finite prediction, with the step);
    the files SUMO wrote; ``backend``: "libsumo" or "traci"."""

    label: str
    steps: int
    backend: str
    tracks: dict[str, Track] = field(default_factory=dict)
    controlled: list[str] = field(default_factory=list)
    collisions: list[Collision] = field(default_factory=list)
    failures: dict[str, int] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Probe:
    """A configuration as SUMO loads it: the vType's attributes (for the IDM reference's copy,
    ``sumo_scenario.vtype_attributes``) and the configuration's own additional files
    (absolute)."""

    vtype_attributes: dict[str, str]
    additional_files: list[str]


@dataclass(frozen=True)
class State:
    """Vehicles' states after a step, ``(N,)`` each (``Track``'s units; a leader's speed NaN
    and acceleration 0 where there is none)."""

    vehicles: list[str]
    position_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    gap_m: np.ndarray
    leaders: list[str]
    leader_speed_mps: np.ndarray
    leader_accel_mps2: np.ndarray

    def subset(self, keep: list[int]) -> State:
        arrays = ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps",
                  "leader_accel_mps2")  # fmt: skip
        picked = {k: getattr(self, k)[keep] for k in arrays}
        return State([self.vehicles[i] for i in keep], leaders=[self.leaders[i] for i in keep],
                     **picked)  # fmt: skip


class PolicyDriver:
    """The policy (``simulation.policy.Policy``) driving SUMO's vehicles: each vehicle's raw
    history of the model's inputs, one batched step for all of them.

    Inputs from SUMO (``COLUMNS``): ``speed_long_mps``, ``accel_long_mps2``, and with a leader
    ``front_found`` 1, ``front_gap_m`` (the bumper gap plus ``ego_front_m``: the store's gap
    runs from the vehicle-frame origin), ``front_rel_speed_long_mps`` (leader minus own speed)
    and ``front_accel_long_mps2``; without one, ``front_found`` 0 and those 0, as the store
    has them. Every other input is the Policy's straight-road value. A vehicle's history
    before its first step is ``start`` (``rows``, ``(history, len(COLUMNS))``: the generated
    platoon's warm-up), or else that first state, held.
    """

    COLUMNS = (SPEED, ACCEL, GAP, REL_SPEED, LEAD_ACCEL, FOUND)

    def __init__(self, policy: Policy, ego_front_m: float, start: np.ndarray | None = None):
        if start is not None and start.shape != (policy.history, len(self.COLUMNS)):
            raise ValueError(f"start is {start.shape}, not {(policy.history, len(self.COLUMNS))}")
        self.policy = policy
        self.ego_front_m = ego_front_m
        self.start = start
        self.history: dict[str, deque] = {}

    @property
    def label(self) -> str:
        return self.policy.label

    def rows(self, speed, accel, gap, leader_speed, leader_accel) -> np.ndarray:
        """``(N, len(COLUMNS))`` raw inputs from states (``State``'s units: a NaN gap is no
        leader)."""
        found = np.isfinite(gap)
        return np.stack([
            np.asarray(speed, np.float64),
            np.asarray(accel, np.float64),
            np.where(found, gap + self.ego_front_m, 0.0),
            np.where(found, leader_speed - speed, 0.0),
            np.where(found, leader_accel, 0.0),
            found.astype(np.float64),
        ], axis=1)  # fmt: skip

    def act(self, state: State, dt: float) -> np.ndarray:
        """The speed (m/s) each vehicle reaches after ``dt``; NaN where the model failed."""
        rows = self.rows(state.speed_mps, state.accel_mps2, state.gap_m,
                         state.leader_speed_mps, state.leader_accel_mps2)  # fmt: skip
        n = self.policy.history
        for v, row in zip(state.vehicles, rows, strict=True):
            h = self.history.get(v)
            if h is not None:
                h.append(row)
            elif self.start is not None:
                self.history[v] = deque(self.start, maxlen=n)
            else:
                self.history[v] = deque([row] * n, maxlen=n)
        window = np.stack([np.stack(self.history[v]) for v in state.vehicles])  # (N, L, C)
        columns = {c: window[:, :, j] for j, c in enumerate(self.COLUMNS)}
        return self.policy.step(self.policy.window(columns), state.speed_mps, dt).speed_mps

    def forget(self, vehicle: str) -> None:
        self.history.pop(vehicle, None)


def _libsumo():
    """libsumo, or None where it is not installed. Its import prints (to stdout) a warning
    that the installed pyarrow is not the version its own bundled Arrow was built with: it
    bundles its own copy under another name, and drivecast writes no Parquet through SUMO."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo
    except ImportError:
        return None
    return libsumo


def _start(cmd: list[str], err_path: str, backend: str | None, sumocfg: str):
    """Start SUMO with ``cmd``; the module of the connection (libsumo or traci). What SUMO
    writes to its standard error while it loads goes to ``err_path``'s ``.stderr``, not to the
    terminal; ScenarioError with SUMO's own first error line if the configuration does not
    load (libsumo's exception says only "Process Error" for some), naming ``sumocfg``."""
    lib = _libsumo() if backend in (None, "libsumo") else None
    if backend == "libsumo" and lib is None:
        raise RuntimeError("libsumo is not installed")
    stderr_path = err_path.removesuffix(".log") + ".stderr"
    if lib is not None:
        try:
            with _fd2_to(stderr_path):
                lib.start(cmd)
        except lib.TraCIException as exc:
            why = _first_error(stderr_path) or str(exc)
            raise ScenarioError(f"{sumocfg} does not load: {why}") from None
        return lib
    import traci
    from sumolib.miscutils import getFreeSocketPort

    port = getFreeSocketPort()
    with open(stderr_path, "w") as err:
        proc = subprocess.Popen([*cmd, "--remote-port", str(port)], stdout=subprocess.DEVNULL,
                                stderr=err)  # fmt: skip
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            traci.init(port, numRetries=20, proc=proc)
    except (traci.TraCIException, traci.FatalTraCIError):
        proc.kill()
        proc.wait()
        why = _first_error(stderr_path) or "SUMO did not start"
        raise ScenarioError(f"{sumocfg} does not load: {why}") from None
    return traci


@contextlib.contextmanager
def _fd2_to(path: str):
    """The process's file descriptor 2 (where libsumo's C++ writes) into ``path`` meanwhile."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(path, "w") as f:
            os.dup2(f.fileno(), 2)
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


def _first_error(path: str) -> str:
    """SUMO's first error line in the file ``path``, without its ``Error: `` prefix; "" for
    none."""
    try:
        with open(path) as f:
            text = f.read()
    except FileNotFoundError:
        return ""
    return _one_line(text)


def _one_line(text: str) -> str:
    """SUMO's first error line of ``text``, without its ``Error: `` prefix (with the next
    line when that is the first's continuation, SUMO's ``(At line/column ...)``)."""
    lines = [x.strip() for x in text.splitlines() if x.strip()]
    at = next((i for i, x in enumerate(lines) if x.startswith("Error:")), None)
    if at is None:
        return ""
    first = lines[at].removeprefix("Error:").strip()
    more = lines[at + 1].removeprefix("Error:").strip() if at + 1 < len(lines) else ""
    return f"{first} {more}" if more.startswith("(At line") else first


def run_sumo(
    sumocfg: str,
    vtype: str,
    steps: int,
    out_prefix: str,
    driver: PolicyDriver | None,
    leader: tuple[str, Sequence[float]] | None = None,
    additional: Sequence[str] = (),
    label: str | None = None,
    backend: str | None = None,
) -> SumoRun:
    """Run ``sumocfg`` for ``steps`` steps (module docstring), every vehicle of ``vtype``
    driven by ``driver``; ``driver`` None: the IDM reference, each such vehicle switched to
    ``IDM_VTYPE``, defined in one of ``additional`` (given with the configuration's own).
    ``leader``: ``(vehicle, speeds)``, a scripted vehicle set to ``speeds[k + 1]`` after step
    k (``speeds[0]``: its departure speed). Files: ``out_prefix`` + ``.fcd.xml``,
    ``.collisions.xml``, ``.log`` (SUMO's warnings). ``backend``: "libsumo", "traci" or None
    (libsumo where installed). ScenarioError for a configuration that does not load or has no
    vType ``vtype`` (``probe`` says so before any run)."""
    files = {"fcd": out_prefix + ".fcd.xml", "collisions": out_prefix + ".collisions.xml",
             "log": out_prefix + ".log"}  # fmt: skip
    cmd = [binary("sumo"), "-c", sumocfg, *OPTIONS, "--fcd-output", files["fcd"],
           "--collision-output", files["collisions"], "--error-log", files["log"]]  # fmt: skip
    if additional:
        cmd += ["--additional-files", ",".join(additional)]
    sim = _start(cmd, files["log"], backend, sumocfg)
    try:
        _check_vtype(sim, sumocfg, vtype)
        if driver is None and IDM_VTYPE not in sim.vehicletype.getIDList():
            raise ValueError(f"the IDM reference's vType {IDM_VTYPE} is in none of {additional}")
        label = label or (driver.label if driver else IDM_LABEL)
        run = SumoRun(label, steps, sim.__name__.split(".")[0], files=files)
        _loop(sim, vtype, driver, leader, run)
        return run
    finally:
        sim.close()


def probe(sumocfg: str, vtype: str, log_path: str, backend: str | None = None) -> Probe:
    """Load ``sumocfg`` without a step (SUMO's messages into ``log_path``): ScenarioError if it
    does not load or has no vType ``vtype``, before anything else is done."""
    from simulation.sumo_scenario import config_files, vtype_attributes

    sim = _start([binary("sumo"), "-c", sumocfg, *OPTIONS, "--error-log", log_path], log_path,
                 backend, sumocfg)  # fmt: skip
    try:
        _check_vtype(sim, sumocfg, vtype)
        return Probe(vtype_attributes(sim, vtype), config_files(sim, sumocfg))
    finally:
        sim.close()


def _check_vtype(sim, sumocfg: str, vtype: str) -> None:
    types = sim.vehicletype.getIDList()
    if vtype not in types:
        known = [t for t in types if not t.startswith("DEFAULT_")]
        raise ScenarioError(f"{sumocfg} has no vType {vtype!r} (its vTypes: {known})")


def _loop(sim, vtype: str, driver, leader, run: SumoRun) -> None:
    v = sim.vehicle
    lead_id, lead_speeds = leader if leader else (None, ())
    driving: list[str] = []  # the controlled vehicles in the network, in departure order
    seen: set[tuple[str, str]] = set()
    for k in range(run.steps):
        sim.simulationStep()
        for veh in sim.simulation.getDepartedIDList():
            if veh == lead_id:
                v.setSpeedMode(veh, SPEED_MODE_OFF)
                run.tracks[veh] = Track(veh)
            elif v.getTypeID(veh) == vtype:
                if driver is None:
                    v.setType(veh, IDM_VTYPE)
                else:
                    v.setSpeedMode(veh, SPEED_MODE_OFF)
                driving.append(veh)
                run.controlled.append(veh)
                run.tracks[veh] = Track(veh)
        for veh in sim.simulation.getArrivedIDList():
            if veh in driving:
                driving.remove(veh)
                if driver is not None:
                    driver.forget(veh)
        lead_here = lead_id is not None and lead_id in run.tracks and lead_id in v.getIDList()
        state = _state(sim, ([lead_id] if lead_here else []) + driving)
        for i, veh in enumerate(state.vehicles):
            t = run.tracks[veh]
            t.step.append(k)
            for name in ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps"):
                getattr(t, name).append(float(getattr(state, name)[i]))
            t.leader.append(state.leaders[i])
            t.speed_mode = v.getSpeedMode(veh)
        for c in sim.simulation.getCollisions():
            if (c.collider, c.victim) not in seen:
                seen.add((c.collider, c.victim))
                run.collisions.append(Collision(k, k * STEP_S, c.collider, c.victim,
                                                c.colliderSpeed, c.victimSpeed))  # fmt: skip
            if c.collider in driving:  # a wreck: it stops where it hit, for the cars behind
                driving.remove(c.collider)
                if driver is not None:
                    driver.forget(c.collider)
                v.setSpeedMode(c.collider, SPEED_MODE_OFF)
                v.setPreviousSpeed(c.collider, 0.0)  # no half-step roll on (ballistic)
                v.setSpeed(c.collider, 0.0)
        ours = [i for i, veh in enumerate(state.vehicles) if veh in driving]
        if driver is not None and ours:
            sub = state.subset(ours)
            for veh, speed in zip(sub.vehicles, driver.act(sub, STEP_S), strict=True):
                if np.isfinite(speed):
                    v.setSpeed(veh, float(speed))
                    continue
                v.setSpeed(veh, -1)  # the model failed: SUMO drives it from here
                v.setSpeedMode(veh, SPEED_MODE_SUMO)
                driving.remove(veh)
                driver.forget(veh)
                run.failures[veh] = k
        if lead_here and k + 1 < len(lead_speeds):
            v.setSpeed(lead_id, float(lead_speeds[k + 1]))


def _state(sim, vehicles: list[str]) -> State:
    """Every vehicle's state now (module docstring, 2)."""
    v = sim.vehicle
    n = len(vehicles)
    pos, speed, accel, gap = np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, np.nan)
    lead_speed, lead_accel = np.full(n, np.nan), np.zeros(n)
    leaders = [""] * n
    for i, veh in enumerate(vehicles):
        pos[i] = v.getLanePosition(veh)
        speed[i] = v.getSpeed(veh)
        accel[i] = v.getAcceleration(veh)
        found = v.getLeader(veh, LOOKAHEAD_M)
        # None (TraCI's legacy answer) or ("", -1): no leader; one further than the lookahead
        # may be returned, and is not one.
        if found and found[0] and found[1] + v.getMinGap(veh) <= LOOKAHEAD_M:
            leaders[i] = found[0]
            gap[i] = found[1] + v.getMinGap(veh)
            lead_speed[i] = v.getSpeed(found[0])
            lead_accel[i] = v.getAcceleration(found[0])
    return State(vehicles, pos, speed, accel, gap, leaders, lead_speed, lead_accel)
