"""KITTI raw and odometry: layout.py (splits, calibration, paths), groundtruth.py (velodyne, annotated PNGs, export),
prepare.py (`camless kitti prepare` into shards)."""
