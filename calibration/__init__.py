"""calibration: camera models, rigid transforms and a TF buffer, hand-eye, F/T compensation, cropping.

Geometry on numpy, scipy and open3d only: no torch, no log formats (it takes arrays and records).
"""
