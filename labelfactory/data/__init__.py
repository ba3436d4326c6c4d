"""Frame model, LiDAR formats and the dataset kinds: each module defining ``ADAPTER`` is one
(:mod:`~labelfactory.data.adapters` collects them)."""
