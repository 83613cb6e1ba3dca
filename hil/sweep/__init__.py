"""`hil sweep`: many independent closed-loop or HIL runs from one typed spec, on Dask.

`spec` reads and expands the sweep spec (studies, parameters, samples, seeds, fault plans)
into keyed runs; `runner` executes one run on a worker (in-process closed loop, or the
two-process lock-step run over Zenoh); `engine` fans the runs out over a Dask cluster
(an embedded LocalCluster on 127.0.0.1, an existing scheduler, or serially), stores each
result as it arrives (so a rerun resumes) and writes the Parquet/CSV table; `plots` draws
metric-vs-parameter and heat-map PNGs with an HTML index. docs/sweeps.md is the manual.
"""
