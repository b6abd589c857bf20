"""The model study: ``plan`` (datasets, run configs), ``factors`` (what is changed, one at a
time), ``run`` (train and score every run into study.json) and ``render`` (its report from
that file). ``python -m pipelines.study``."""
