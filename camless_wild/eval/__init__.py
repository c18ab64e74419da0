"""Evaluation protocols: KITTI Eigen depth, improved ground truth, odometry ATE, intrinsics (METHOD.md section 5)."""
