"""A job from its description to its store: the job model (``model``, validated by
pydantic for the TOML file and the REST API alike), the TOML loader (``jobfile``), the
paths a job may touch (``paths``), the stages strung together (``pipeline``) and the one
driver (``driver``) whose executors (``executors``: serial, local pool, Dask) and the
service's scheduler commit blocks the same way.
"""
