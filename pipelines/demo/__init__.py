"""The demo: ``plan`` (its data and schedule), ``run`` (synthesise, prepare, train, evaluate,
predict into results.json), ``render`` (report.md from that file), ``choice`` (which model it
trains, by measurement). ``python -m pipelines.demo``."""
