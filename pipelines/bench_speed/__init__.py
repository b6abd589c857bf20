"""The speed benchmark (``python -m pipelines.bench_speed``): ``harness`` times; ``cpu`` (kernels
and inference), ``training``, ``temporal``, ``data``, ``viewer`` and ``gpu`` hold the rows;
``fresh`` runs a row in a new process, ``render`` writes the tables and ``run`` is the command
line."""
