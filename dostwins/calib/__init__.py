"""Calibration of a twin from a real cell's recordings: the drive (system identification from joint logs), the
cameras (ChArUco intrinsics and hand-eye extrinsics) and the appearance (colour and light from recorded frames).

The commands (``dostwins excite``, ``dostwins board``, ``dostwins calibrate controller|camera|appearance``) are
registered by :mod:`dostwins.calib.commands`.
"""
