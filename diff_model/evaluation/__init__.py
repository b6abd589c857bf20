"""Scoring: the paper's metrics, evaluation of predictors, intervals and uncertainty."""
