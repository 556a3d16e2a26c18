"""rt_controller: the controller side of the HDD servo loop.

Reference trajectories (``trajectory``: the SMART minimum-jerk seek of the IDCARC
paper's Appendix I and random seek/track-following workloads) and the paper's
performance indices and PES statistics (``indices``, Sec. IV.A and IV.E).

Units everywhere: position in metres, time in seconds, current in amperes.
"""
