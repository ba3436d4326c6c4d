"""Offboard tracking of the label pool over whole scenes (the ``track`` stage's algorithm).

* :mod:`~labelfactory.tracking.world`: boxes and velocities between LiDAR and global frames.
* :mod:`~labelfactory.tracking.kalman`: constant-velocity Kalman filter and RTS smoother.
* :mod:`~labelfactory.tracking.association`: gated Hungarian association, births and deaths.
* :mod:`~labelfactory.tracking.refinement`: one track's size, heading, centres and velocity.
* :mod:`~labelfactory.tracking.recall`: gap boxes, flicker, track scores.
* :mod:`~labelfactory.tracking.scene`: the above over one scene (:func:`~labelfactory.tracking.scene.track_scene`).
* :mod:`~labelfactory.tracking.codec`: ``schemas.TRACKED_LABELS`` rows <-> ``Boxes``.
* :mod:`~labelfactory.tracking.metrics`: heading reversal, scale and velocity errors for ``report pool``.
"""
