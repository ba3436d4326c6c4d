"""Lifting 2D detections to 3D boxes from LiDAR geometry alone (no learned parameters).

* :func:`lift_frame` (``gbs`` stage): one proposal per 2D detection, preset ``fnp`` (a faithful,
  vectorised Find n' Propagate Greedy Box Seeker) or ``default`` (ours: ground-aware,
  visibility-checked coarse-to-fine search, cross-camera merging);
* :func:`discover_frame` (``discovery`` stage): class-agnostic, prior-free boxes from multi-scale
  clustering inside each 2D box's frustum (OP3Det-style).

Modules: :mod:`.frustum` (camera geometry), :mod:`.ground`, :mod:`.scoring` (evidence terms),
:mod:`.evidence` (a camera's detections' returns), :mod:`.objective` (the default preset's
batched objective), :mod:`.gbs_fnp`, :mod:`.gbs_default` (its knobs: :mod:`.search_params`),
:mod:`.merge`, :mod:`.discovery`, :mod:`.config`.
"""

from labelfactory.lifting.config import DiscoveryConfig, GBSConfig
from labelfactory.lifting.discovery import discover_frame
from labelfactory.lifting.lift import lift_frame

__all__ = ["DiscoveryConfig", "GBSConfig", "discover_frame", "lift_frame"]
