"""Samples and batches: pairs of a shard folder at a fixed size for training, full clouds for
evaluation, and the batch every model reads."""
