"""The site's lanes in ground coordinates, for OBUs that report x/y rather than road positions.

The ground frame of a site is the frame of its SUMO network (sim/network.py: x along the
mainline, 0 at the gore), the frame the site file's camera pose is given in; the lane centre
lines come from that network as netconvert builds it, so the map and the twin agree to the
centimetre. A roadside unit on a real site would load its surveyed lane map instead; the binding
only needs a LaneMap.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from rampguide.config import Site
from services.rsu_gateway.binding import LaneMap


def lane_edges(site: Site) -> dict[str, list[tuple[str, int, float]]]:
    """What each lane of the site's network is in road coordinates (as sim/arm.py's snapshot
    has it): edge id -> per lane index (part, mainline lane, distance where the edge starts)."""
    from sim.network import EDGE_MAIN_DOWN, EDGE_MAIN_UP, EDGE_MERGE, EDGE_R1, EDGE_R2

    n = site.mainline_lanes
    up, r3 = site.upstream_length_m, site.r3_length_m
    return {
        EDGE_MAIN_UP: [("mainline", i, 0.0) for i in range(n)],
        EDGE_MERGE: [("r3", 0, 0.0)] + [("mainline", i, up) for i in range(n)],
        EDGE_MAIN_DOWN: [("mainline", i, up + r3) for i in range(n)],
        EDGE_R1: [("r1", 0, 0.0)],
        EDGE_R2: [("r2", 0, 0.0)],
    }


def site_lane_map(site: Site, max_offset_m: float = 3.5) -> LaneMap:
    """Build the site's network (netconvert, about a second) and read its lane centre lines."""
    from sim.network import build_network

    with tempfile.TemporaryDirectory(prefix="rampguide-lanes-") as tmp:
        net = build_network(site, Path(tmp) / "site.net.xml")
        return LaneMap.from_sumo_net(net, lane_edges(site), max_offset_m)
