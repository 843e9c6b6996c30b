"""The fixed limits of what clients may send (SPEC.md, section 7), as numbers.

Every number a client gives the server is finite and lies in a documented range; these
are the ranges of the scene, the clocks and the sizes that do not depend on the server's
settings. A server announces them, with its own settings, in ``hello.limits``.
"""

from __future__ import annotations

import math

#: Half the side of the floor, metres: scene positions have ``|x|, |z| <= FLOOR_EXTENT``.
FLOOR_EXTENT = 1000.0
#: Heights above (or below) the floor, metres: ``|y| <= HEIGHT_EXTENT``.
HEIGHT_EXTENT = 100.0
#: Headings in radians about +Y: ``|heading| <= MAX_HEADING`` (one turn either way).
MAX_HEADING = 2.0 * math.pi
#: Floor regions of a subscription: radius in ``[0, MAX_REGION_RADIUS]`` metres (it
#: covers the whole floor from any point on it).
MAX_REGION_RADIUS = 4.0 * FLOOR_EXTENT
#: Clock readings a client sends for echoing (``ping.client_time``, ``pong.server_time``):
#: ``|t| <= MAX_CLOCK`` (seconds or milliseconds since 1970 both fit).
MAX_CLOCK = 1e15
#: A BML document (``bml.xml``, a REST BML body) or an EmotionML document, bytes.
MAX_BML_BYTES = 256 * 1024
#: The longest a BML block may last, from its start to its end, seconds.
MAX_BLOCK_SECONDS = 600.0


def scene_limits() -> dict[str, float]:
    """The scene's limits as ``hello.limits`` lists them."""
    return {
        "floor_extent": FLOOR_EXTENT,
        "height_extent": HEIGHT_EXTENT,
        "max_heading": MAX_HEADING,
        "max_region_radius": MAX_REGION_RADIUS,
        "max_bml_bytes": MAX_BML_BYTES,
        "max_block_seconds": MAX_BLOCK_SECONDS,
    }
