"""The ground truth's own error on the benchmark's synthetic root, for every flow and label rule."""
