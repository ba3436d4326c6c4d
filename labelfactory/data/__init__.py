"""Frame model and dataset adapters (nuscenes, nuscenes-info, kitti, synthetic)."""
