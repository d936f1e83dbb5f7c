"""The operator's frame, in which commands and scenarios speak: the operator stands at the origin facing +x.

forward = away from the operator (+x), back = towards them, left = the operator's own left (+y), right = -y,
up / down = altitude (z).
"""

from __future__ import annotations

DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "forward": (1.0, 0.0, 0.0),
    "back": (-1.0, 0.0, 0.0),
    "left": (0.0, 1.0, 0.0),
    "right": (0.0, -1.0, 0.0),
    "up": (0.0, 0.0, 1.0),
    "down": (0.0, 0.0, -1.0),
}
