"""How far the hand-built per-part estimates go on the benchmark's validation subjects, without training."""
