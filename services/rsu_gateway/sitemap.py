"""The site's lane map for OBUs that report x/y rather than road positions: the road map the
camera pipeline uses (services/perception/roadmap.py, the site's SUMO network as netconvert
builds it, in the network's ground frame), with the binder's wider reach off a lane's centre
line (an OBU's GNSS position is noisier than a camera's contact point). A roadside unit on a
real site would load its surveyed lanes into a RoadMap instead; the binding only needs one.
"""

from __future__ import annotations

from rampguide.config import Site
from services.guidance.core import Geometry
from services.perception.roadmap import RoadMap
from services.rsu_gateway.binding import LANE_MAX_OFFSET_M


def site_lane_map(site: Site, geo: Geometry, max_offset_m: float = LANE_MAX_OFFSET_M
                  ) -> RoadMap:
    """Build the site's network (netconvert, about a second) and read its lane centre lines."""
    return RoadMap.from_site(site, geo, max_offset_m=max_offset_m)
