"""The preprocessing service: job database, scheduler, executors and the REST API.

Installed as ``avrcl.service``.
"""
