"""Studies built from the pipeline: parameter sweeps (serial, process, Dask), the
communication study, benchmarks and the self-test campaign.  May import every stage above.
"""
