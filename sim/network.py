"""SUMO network of a merge area, generated from the site file through netconvert (plain XML).

Edges, in driving order:
  main_up   mainline from where traffic enters to the gore (station -upstream_length .. 0)
  merge     the mainline beside R3: lane 0 is the merge lane R3, lanes 1.. the mainline
  main_down the mainline after R3 ends
  ramp_r1   curved ramp entry R1
  ramp_r2   straight acceleration segment R2, ending at the gore
The merge lane has no connection onward, so a ramp vehicle must change left before R3 ends.
"""

from __future__ import annotations

import math
import subprocess
import tempfile
from pathlib import Path

from rampguide.config import Site

EDGE_MAIN_UP = "main_up"
EDGE_MERGE = "merge"
EDGE_MAIN_DOWN = "main_down"
EDGE_R1 = "ramp_r1"
EDGE_R2 = "ramp_r2"
RAMP_VCLASS = "custom1"  # the vehicle class of ramp traffic, the only one allowed on R3
ROUTE_MAIN = (EDGE_MAIN_UP, EDGE_MERGE, EDGE_MAIN_DOWN)
ROUTE_RAMP = (EDGE_R1, EDGE_R2, EDGE_MERGE, EDGE_MAIN_DOWN)

# The ramp meets the mainline at a shallow angle; the lateral offset only shapes the drawing.
_RAMP_ANGLE_RAD = math.radians(4.0)


def _netconvert() -> str:
    import sumo

    return str(Path(sumo.SUMO_HOME) / "bin" / "netconvert")


def _arc(start: tuple[float, float], heading: float, radius: float, length: float,
         steps: int = 12) -> list[tuple[float, float]]:
    """Points of a left-turning arc that ends at `start` heading `heading` (built backwards)."""
    pts = []
    sweep = length / radius
    cx = start[0] - radius * math.sin(heading)
    cy = start[1] + radius * math.cos(heading)
    for i in range(steps + 1):
        ang = heading - sweep * (1 - i / steps)
        pts.append((cx + radius * math.sin(ang), cy - radius * math.cos(ang)))
    return pts


def _fmt(points: list[tuple[float, float]]) -> str:
    return " ".join(f"{x:.2f},{y:.2f}" for x, y in points)


def write_plain_xml(site: Site, folder: Path) -> tuple[Path, Path, Path]:
    """nodes, edges and connections files for netconvert."""
    r2_start = (-site.r2_length_m * math.cos(_RAMP_ANGLE_RAD),
                -site.r2_length_m * math.sin(_RAMP_ANGLE_RAD) - 3.5)
    gore_ramp = (0.0, -3.5)
    arc = _arc(r2_start, _RAMP_ANGLE_RAD, site.r1_curve_radius_m, site.r1_length_m)
    r1_start = arc[0]
    n = site.mainline_lanes
    lanes_merge = n + 1
    nodes = {
        "main_start": (-site.upstream_length_m, 0.0),
        "gore": (0.0, 0.0),
        "r3_end": (site.r3_length_m, 0.0),
        "main_end": (site.r3_length_m + site.downstream_length_m, 0.0),
        "r1_start": r1_start,
        "r2_start": r2_start,
    }
    nod = folder / "site.nod.xml"
    nod.write_text("<nodes>\n" + "".join(
        f'  <node id="{k}" x="{x:.2f}" y="{y:.2f}" type="priority"/>\n'
        for k, (x, y) in nodes.items()) + "</nodes>\n")
    v_main = site.mainline_speed_limit_mps
    edges = [
        (EDGE_MAIN_UP, "main_start", "gore", n, v_main, site.upstream_length_m, None),
        (EDGE_MERGE, "gore", "r3_end", lanes_merge, v_main, site.r3_length_m, None),
        (EDGE_MAIN_DOWN, "r3_end", "main_end", n, v_main, site.downstream_length_m, None),
        (EDGE_R1, "r1_start", "r2_start", 1, site.r1_speed_limit_mps, site.r1_length_m,
         _fmt(arc)),
        (EDGE_R2, "r2_start", "gore", 1, site.r2_speed_limit_mps, site.r2_length_m,
         _fmt([r2_start, gore_ramp])),
    ]
    edg = folder / "site.edg.xml"
    body = []
    for eid, frm, to, lanes, speed, length, shape in edges:
        extra = f' shape="{shape}"' if shape else ""
        # The mainline has the right of way over the ramp at the gore junction.
        prio = 1 if eid in (EDGE_R1, EDGE_R2) else 3
        head = (f'  <edge id="{eid}" from="{frm}" to="{to}" numLanes="{lanes}" '
                f'speed="{speed:.3f}" length="{length:.2f}" priority="{prio}"{extra}')
        if eid == EDGE_MERGE:
            # R3 is for ramp traffic only: mainline drivers never consider it a lane of theirs,
            # so nothing on the ramp can touch them before a ramp vehicle enters their lane.
            body.append(head + f'>\n    <lane index="0" allow="{RAMP_VCLASS}"/>\n  </edge>\n')
        else:
            body.append(head + "/>\n")
    edg.write_text("<edges>\n" + "".join(body) + "</edges>\n")
    con = folder / "site.con.xml"
    cons = [f'  <connection from="{EDGE_R2}" to="{EDGE_MERGE}" fromLane="0" toLane="0"/>\n']
    for i in range(n):
        cons.append(f'  <connection from="{EDGE_MAIN_UP}" to="{EDGE_MERGE}" fromLane="{i}" '
                    f'toLane="{i + 1}"/>\n')
        cons.append(f'  <connection from="{EDGE_MERGE}" to="{EDGE_MAIN_DOWN}" '
                    f'fromLane="{i + 1}" toLane="{i}"/>\n')
    cons.append(f'  <connection from="{EDGE_R1}" to="{EDGE_R2}" fromLane="0" toLane="0"/>\n')
    con.write_text("<connections>\n" + "".join(cons) + "</connections>\n")
    return nod, edg, con


def build_network(site: Site, out_file: Path) -> Path:
    """Write the SUMO .net.xml for the site; raises RuntimeError with netconvert's message."""
    out_file = Path(out_file)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="rampguide-net-") as tmp:
        nod, edg, con = write_plain_xml(site, Path(tmp))
        cmd = [_netconvert(), "--node-files", str(nod), "--edge-files", str(edg),
               "--connection-files", str(con), "--output-file", str(out_file),
               "--no-turnarounds", "true", "--junctions.corner-detail", "0",
               "--no-internal-links", "true", "--default.lanewidth", "3.5",
               "--offset.disable-normalization", "true", "--xml-validation", "never",
               "--no-warnings", "true"]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            raise RuntimeError(f"netconvert failed for site '{site.name}': "
                               f"{res.stderr.strip() or res.stdout.strip()}")
    return out_file
