"""``schemas.TRACKED_LABELS`` rows <-> :class:`~labelfactory.boxes.Boxes`: the ``labels`` codec's
fields plus ``track_ids`` (``track_id``) and ``changed`` (``track_changed``, lists of field names)."""

from __future__ import annotations

from labelfactory.schemas import TRACKED_LABELS
from labelfactory.schemas.codecs import LABELS_CODEC, BoxCodec

TRACKED_LABELS_CODEC = BoxCodec("tracked_labels", TRACKED_LABELS,
                                {**LABELS_CODEC.fields, "track_id": "track_ids", "track_changed": "changed"})
