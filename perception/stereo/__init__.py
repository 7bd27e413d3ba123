"""Stereo: SGBM and PSMNet disparity, disparity -> velodyne-frame points."""
