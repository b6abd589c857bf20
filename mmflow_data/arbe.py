"""The Arbe radar of mmBody as measured on the real data (``shared/reference/
mmbody_format.md``): its detection grid and frame rate. The one definition that the
synthetic radar, the preparation defaults and the model configs import."""

#: Range bin (m).
RANGE_STEP_M = 0.1066
#: Radial-velocity bin (m/s): raw column 4 is quantised to it.
VELOCITY_STEP_MPS = 0.070953369
#: Direction-cosine bins: u = x / r (azimuth) and w = z / r (elevation).
U_STEP = 0.01578
W_STEP = 0.02104
#: Power bin (dB).
POWER_STEP_DB = 0.0625
#: Frames per second of the recordings (the measured prior's C).
FRAME_RATE_HZ = 30.0
