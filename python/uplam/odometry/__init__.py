"""Pose sources computed from the sensor data itself (LiDAR odometry), not ground truth."""
