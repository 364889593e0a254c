"""When a network's detection is trusted: one confidence threshold for every service.

The networks' confidence is the probability mass at the heatmap peak of a key point (the needle
tip).  ``MIN_CONFIDENCE`` is the threshold at which their held-out failures are counted as flagged
(``models/*.md``): below it inference reports the key point as not visible, the OCT planner does
not steer the scan by it, and the robot's workflow does not act on it.  Each service's setting
defaults to this value, so all of them trust exactly what perception vouches for.
"""

from __future__ import annotations

MIN_CONFIDENCE = 0.3
