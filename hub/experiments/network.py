"""The SUMO network and traffic demand of the traffic-flow experiment, built from the XML sources here.

``sumo_net/revisor.{nod,edg,con,typ}.xml`` are plain netconvert inputs written for this project (nothing
is downloaded); :func:`build_network` runs SUMO's ``netconvert`` on them into a working directory and
:func:`write_routes` writes the background demand (random, continuous flows on every entry lane).

Ego route (about 1.1 km, x east / y north, metres): ``s1`` straight 3 lanes (300 m) -> ``c1`` left curve
R = 150 m, 3 lanes (236 m) -> ``m2`` on-ramp merge: 3 lanes plus the acceleration lane of ramp ``r1``
(150 m) -> ``m3`` 3 lanes (150 m) -> priority junction ``n4`` with the two-way cross street
``xWin/xEout/xEin/xWout`` (the cross street yields) -> ``m4`` 3 lanes (200 m) to the goal.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

NET_DIR = Path(__file__).with_name("sumo_net")
EGO_ROUTE = ("s1", "c1", "m2", "m3", "m4")

# Background demand, vehicles per hour; every flow departs on a random lane at the maximum speed.
FLOWS_VPH: dict[str, tuple[tuple[str, ...], float]] = {
    "main": (EGO_ROUTE, 1600.0),
    "main_right": (("s1", "c1", "m2", "m3", "xEout"), 150.0),
    "ramp": (("r1", "m2", "m3", "m4"), 500.0),
    "xw_straight": (("xWin", "xEout"), 300.0),
    "xw_left": (("xWin", "m4"), 100.0),
    "xe_straight": (("xEin", "xWout"), 300.0),
    "xe_right": (("xEin", "m4"), 100.0),
}

# Background vehicle types. Aggressive by parameters (short headway tau, small minGap, speeding, assertive
# and impatient lane changing, occasional disregard of junction foes, strong random dawdling sigma);
# the experiment adds scripted disturbances on top (see hub.experiments.sumo_run).
_AGGRESSIVE = (
    'decel="5.0" emergencyDecel="9.0" sigma="0.6" tau="0.6" minGap="1.0" '
    'speedFactor="normc(1.15,0.1,0.9,1.4)" lcAssertive="3" lcSpeedGain="3" lcCooperative="0.1" '
    'lcImpatience="0.8" lcKeepRight="0" jmIgnoreFoeProb="0.2" jmIgnoreFoeSpeed="20"'
)
VTYPES_XML = f"""
    <vType id="car" length="4.5" width="1.8" accel="3.0" {_AGGRESSIVE} probability="0.85"/>
    <vType id="van" length="6.5" width="2.1" accel="2.5" {_AGGRESSIVE} probability="0.10"/>
    <vType id="truck" length="10.0" width="2.5" accel="1.5" {_AGGRESSIVE} probability="0.05"/>
"""
EGO_VTYPE_XML = ('<vType id="ego" length="4.6" width="1.9" accel="3.0" decel="4.5" emergencyDecel="8.0" '
                 'sigma="0" tau="1.0" minGap="2.0" speedFactor="1.0" color="1,0,0"/>')


def sumo_binary(name: str) -> str:
    """Path of a SUMO binary from the eclipse-sumo wheel (sets SUMO_HOME if unset)."""
    try:
        import sumo  # the eclipse-sumo wheel

        os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
    except ImportError:
        pass
    import sumolib

    return sumolib.checkBinary(name)


def build_network(work_dir: Path) -> Path:
    """netconvert the XML sources into ``work_dir/revisor.net.xml`` (rebuilt only if missing)."""
    work_dir.mkdir(parents=True, exist_ok=True)
    net = work_dir / "revisor.net.xml"
    if net.exists():
        return net
    cmd = [
        sumo_binary("netconvert"),
        "--node-files", str(NET_DIR / "revisor.nod.xml"),
        "--edge-files", str(NET_DIR / "revisor.edg.xml"),
        "--connection-files", str(NET_DIR / "revisor.con.xml"),
        "--type-files", str(NET_DIR / "revisor.typ.xml"),
        "--no-turnarounds", "true",
        "--no-warnings", "true",
        "--output-file", str(net),
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return net


def write_routes(work_dir: Path, end_s: float) -> Path:
    """Background demand: one random flow per route (Bernoulli departures each second)."""
    lines = ["<routes>", '    <vTypeDistribution id="bg">', VTYPES_XML, "    </vTypeDistribution>",
             f"    {EGO_VTYPE_XML}"]
    for name, (edges, _) in FLOWS_VPH.items():
        lines.append(f'    <route id="{name}" edges="{" ".join(edges)}"/>')
    for name, (_, vph) in FLOWS_VPH.items():
        lines.append(f'    <flow id="f_{name}" type="bg" route="{name}" begin="0" end="{end_s:.0f}" '
                     f'probability="{vph / 3600.0:.4f}" departLane="random" departSpeed="max"/>')
    lines.append("</routes>")
    path = work_dir / "revisor.rou.xml"
    path.write_text("\n".join(lines) + "\n")
    return path
