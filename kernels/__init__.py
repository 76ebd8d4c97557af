"""OpenCL C sources (``*.cl``), installed as the package data folder ``avrcl/kernels``."""
