"""Learned visual odometry (PointNav-VO style ResNet-18 per action) and classical baselines."""
