"""SUMO's programs and the files of a ``drivecast sumo`` run (docs/simulation.md, "SUMO").

- ``sumo_home()``: where the eclipse-sumo wheel (the ``[sumo]`` extra) put SUMO; ``SumoMissing``
  names the extra when it is not installed.
- ``write_platoon_scenario``: a generated scenario, a straight single-lane road built by
  ``netgenerate`` (a 2 x 1 grid: one edge each way, ``ROAD_EDGE`` used) long enough for the
  leader's whole drive, a leader and ``followers`` cars of ``PLATOON_VTYPE`` departing at
  t = 0, ``gap_m`` bumper to bumper (SUMO's insertion checks off: the gap is the driver's own
  warm-up's), and the ``.sumocfg`` naming them.
- ``write_idm_vtype``: the SUMO-IDM reference's vType, a copy of the policy vType's attributes
  (read from the loaded configuration: ``vtype_attributes``) with ``carFollowModel="IDM"``, as
  an additional file.
- ``config_files``: a loaded configuration's own additional files, absolute, so the
  reference's vType can be given beside them (a command-line ``--additional-files``
  replaces the configuration's list).
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

from simulation.platoon import CAR_LENGTH_M, CRUISE_MPS

ROAD_EDGE = "A0B0"  # netgenerate's grid edge from junction A0 to B0
LEADER_ID, LEADER_VTYPE, PLATOON_VTYPE = "leader", "leader", "drivecast"
IDM_VTYPE = "drivecast_idm"
# The platoon's car (simulation/platoon.py's length) with SUMO's passenger defaults (accel 2.6,
# decel 4.5 m/s^2: SUMO-IDM's a and b in the reference, minGap 2.5 m, tau 1 s: its s0 and T),
# never dawdling (sigma 0), every car wishing the same speed (speedDev 0: the road's limit), and
# braking to the policy's -9 m/s^2 in an emergency.
CAR = {"length": f"{CAR_LENGTH_M:g}", "minGap": "2.5", "accel": "2.6", "decel": "4.5",
       "emergencyDecel": "9", "sigma": "0", "speedDev": "0", "maxSpeed": "50"}  # fmt: skip
# The generated road's speed limit (m/s): above every perturbation's speed, so it never binds.
ROAD_SPEED_MPS = 30.0
# Road before the last follower and beyond the leader's last position (m).
ROAD_MARGIN_M = 50.0
# The vType attributes the IDM reference copies (TraCI vehicletype getter → XML attribute).
COPIED = (("getLength", "length"), ("getWidth", "width"), ("getMinGap", "minGap"),
          ("getAccel", "accel"), ("getDecel", "decel"), ("getEmergencyDecel", "emergencyDecel"),
          ("getMaxSpeed", "maxSpeed"), ("getTau", "tau"), ("getSpeedFactor", "speedFactor"),
          ("getSpeedDeviation", "speedDev"), ("getVehicleClass", "vClass"))  # fmt: skip
INSTALL = "pip install 'drivecast[sumo]'"


class SumoMissing(RuntimeError):
    """SUMO is not installed (the message names the extra that installs it)."""


def sumo_home() -> str:
    """The eclipse-sumo wheel's SUMO_HOME (its ``bin/`` holds ``sumo`` and ``netgenerate``);
    importing it also sets the SUMO_HOME environment variable that libsumo and TraCI read."""
    try:
        import sumo
    except ImportError:
        raise SumoMissing(f"SUMO is not installed: {INSTALL}") from None
    return sumo.SUMO_HOME


def binary(name: str) -> str:
    """The path of SUMO's program ``name`` (``sumo``, ``netgenerate``)."""
    path = os.path.join(sumo_home(), "bin", name)
    if not os.access(path, os.X_OK):
        raise SumoMissing(f"SUMO's {name} is not at {path}: {INSTALL}")
    return path


@dataclass(frozen=True)
class Scenario:
    """A scenario to run: its ``.sumocfg``, the vType the policy drives, and (generated
    scenario only) the scripted leader and the followers, front to back."""

    sumocfg: str
    vtype: str
    leader: str | None = None
    followers: tuple[str, ...] = ()


def generate_road(path: str, length_m: float, speed_mps: float = ROAD_SPEED_MPS) -> None:
    """``netgenerate`` a straight single-lane road ``length_m`` long (``ROAD_EDGE``) into the
    network file ``path``; RuntimeError with netgenerate's own message if it fails."""
    cmd = [binary("netgenerate"), "--grid", "--grid.x-number", "2", "--grid.y-number", "1",
           "--grid.x-length", f"{length_m:.1f}", "--default.lanenumber", "1",
           "--default.speed", f"{speed_mps:g}", "--no-turnarounds", "true",
           "--output-file", path]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"netgenerate failed: {done.stderr.strip() or done.stdout.strip()}")


def write_platoon_scenario(
    folder: str,
    name: str,
    followers: int,
    gap_m: float,
    follower_mps: float,
    drive_m: float,
    leader_mps: float = CRUISE_MPS,
) -> Scenario:
    """Write the generated scenario ``name`` into ``folder`` (module docstring):
    ``name.net.xml``, ``name.rou.xml`` and ``name.sumocfg``; ``followers`` cars behind the
    leader, ``gap_m`` bumper to bumper, the leader departing at ``leader_mps``, the followers at
    ``follower_mps``; the road is long enough for the leader to drive ``drive_m`` more."""
    os.makedirs(folder, exist_ok=True)
    length = float(CAR["length"])
    spacing = length + gap_m
    leader_pos = ROAD_MARGIN_M + followers * spacing + length  # front bumper
    generate_road(os.path.join(folder, f"{name}.net.xml"), leader_pos + drive_m + ROAD_MARGIN_M)
    names = tuple(f"f{i}" for i in range(1, followers + 1))
    car = " ".join(f"{k}={quoteattr(v)}" for k, v in CAR.items())
    lines = ["<routes>",
             f'    <vType id="{LEADER_VTYPE}" {car}/>',
             f'    <vType id="{PLATOON_VTYPE}" {car}/>',
             f'    <route id="road" edges="{ROAD_EDGE}"/>']  # fmt: skip
    for i, veh in enumerate((LEADER_ID, *names)):
        lines.append(
            f'    <vehicle id="{veh}" type="{LEADER_VTYPE if i == 0 else PLATOON_VTYPE}" '
            f'route="road" depart="0" departLane="0" departPos="{leader_pos - i * spacing:.3f}" '
            f'departSpeed="{leader_mps if i == 0 else follower_mps:.6g}" '
            'insertionChecks="none"/>'
        )
    lines.append("</routes>")
    with open(os.path.join(folder, f"{name}.rou.xml"), "w") as f:
        f.write("\n".join(lines) + "\n")
    cfg = os.path.join(folder, f"{name}.sumocfg")
    with open(cfg, "w") as f:
        f.write("<configuration>\n    <input>\n"
                f'        <net-file value="{name}.net.xml"/>\n'
                f'        <route-files value="{name}.rou.xml"/>\n'
                "    </input>\n</configuration>\n")  # fmt: skip
    return Scenario(cfg, PLATOON_VTYPE, LEADER_ID, names)


def write_idm_vtype(path: str, attributes: dict[str, str]) -> None:
    """The IDM reference's vType (``IDM_VTYPE``) with ``attributes`` (``vtype_attributes``)."""
    attrs = " ".join(f"{k}={quoteattr(v)}" for k, v in attributes.items())
    with open(path, "w") as f:
        f.write(f'<additional>\n    <vType id="{IDM_VTYPE}" carFollowModel="IDM" {attrs}/>\n'
                "</additional>\n")  # fmt: skip


def vtype_attributes(sim, vtype: str) -> dict[str, str]:
    """``vtype``'s attributes (``COPIED``) as the running simulation ``sim`` (libsumo or
    traci) has them, as XML attribute values."""
    out = {}
    for getter, attr in COPIED:
        value = getattr(sim.vehicletype, getter)(vtype)
        out[attr] = value if isinstance(value, str) else f"{value:.6g}"
    return out


def config_files(sim, sumocfg: str) -> list[str]:
    """The additional files the loaded configuration ``sumocfg`` names, absolute (a relative
    one is relative to the configuration's folder, as SUMO reads it)."""
    value = sim.simulation.getOption("additional-files")
    base = os.path.dirname(os.path.abspath(sumocfg))
    names = [n for n in value.replace(",", " ").split() if n]
    return [n if os.path.isabs(n) else os.path.join(base, n) for n in names]
