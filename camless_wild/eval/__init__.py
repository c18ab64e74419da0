"""Evaluation protocols: KITTI Eigen depth, improved ground truth, odometry ATE, intrinsics (docs/method.md section 5)."""
