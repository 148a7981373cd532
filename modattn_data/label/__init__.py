"""Labelling: camera calibration, Pinocchio kinematics, attention-supervision labels, previews."""
