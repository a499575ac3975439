"""The gripper's proxy ellipsoid (SafeLIBERO's end-effector ellipsoid): the one place its size lives.

The filter, the fit wrapper and the configs take these as defaults; ``benchmark.yaml`` of the
SafeLIBERO data pack states the same numbers (``ee_ellipsoid``), and a test checks they agree.
"""

from __future__ import annotations

EE_SEMI_AXES = (0.06, 0.12, 0.11)
"""Semi-axes (m) along the end-effector frame's x, y (the fingers' closing direction) and z (the approach axis)."""
EE_OFFSET = (0.0, 0.0, -0.08)
"""Centre in the end-effector frame (m): 8 cm back from the grip site, towards the hand."""
TALL_OBJECT_SEMI_AXES = (0.06, 0.12, 0.2)
"""The paper's larger gripper ellipsoid for tall grasped objects (orange juice, milk, alphabet soup)."""
