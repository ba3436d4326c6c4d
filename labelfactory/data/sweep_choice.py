"""The ``sweeps`` key of every stage that reads LiDAR points (``gbs.sweeps``, ``teacher.sweeps``, ...).

``dataset.sweeps = N`` decides what a frame *can* accumulate (the keyframe and N - 1 past sweeps,
:mod:`labelfactory.data.sweeps`); a stage's ``sweeps`` decides how many of them it reads, through
:meth:`labelfactory.data.frame.Frame.with_sweeps` (one selection for every stage). At its default
(unset; ``gbs`` overrides it with 1, its measured best) the key is left out of the stage's cache
key, so adding it changed no cache key.
"""

from __future__ import annotations

from pydantic import Field

from labelfactory.config import Section


class SweepChoice(Section):
    """Mixin of a stage section: its frames are read as ``frame.with_sweeps(section.sweeps)``."""

    #: LiDAR clouds read per frame, newest first: unset = all of dataset.sweeps, 1 = the keyframe
    #: alone (as with dataset.sweeps = 1), k = the keyframe and its k - 1 newest past sweeps (k at
    #: most dataset.sweeps).
    sweeps: int | None = Field(default=None, ge=1, exclude_if=lambda v: v is None)
