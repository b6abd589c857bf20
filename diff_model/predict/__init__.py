"""Every method behind one interface (``predict(sample) -> (N, 3)`` metres): DiFF, DiFF-T, FLOT,
the baselines and the part track; the method registry; whole-recording prediction."""
