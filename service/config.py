"""Service configuration: one TOML file (``deploy/service.toml`` is the annotated sample).

Every setting has a default so ``avrcl serve`` runs with no file at all: bound to
127.0.0.1, state (database, token) under ``$AVRCL_STATE_DIR`` or
``~/.local/state/avrcl``, the local process-pool executor, and the current
directory as the only data root. Paths in the file are relative to the file's folder.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from avrcl.core.errors import AvrclError
from avrcl.core.scene import MAX_SH_ORDER
from avrcl.jobs.model import MAX_BLOCK_SIZE, MAX_INPUTS, MAX_RESOLUTION, parse_size

DEFAULT_PORT = 8642
EXECUTORS = ("local", "dask", "slurm", "pbs")


class ConfigError(AvrclError):
    """A service configuration that cannot be used (names the file and the key)."""


@dataclass(frozen=True)
class Limits:
    """Largest job the service accepts, checked before anything is allocated.

    The job model's own bounds (:mod:`avrcl.jobs.model`) are the defaults and the most a
    configuration may allow; a service may set lower ones.
    """

    max_resolution: int = MAX_RESOLUTION  # voxels along the longest grid axis
    max_block_size: int = MAX_BLOCK_SIZE  # voxels per block edge
    max_order: int = MAX_SH_ORDER  # SH order
    max_input_bytes: int = 1 << 40  # all input files together (bytes)
    max_inputs: int = MAX_INPUTS  # input files per job
    max_queued_jobs: int = 1000  # jobs not yet finished
    max_request_bytes: int = 1 << 20  # a request body (bytes)

    def problems(self) -> list[str]:
        """Limits outside what the job model allows (a configuration cannot raise them)."""
        bounds = {"max_resolution": (1, MAX_RESOLUTION), "max_block_size": (1, MAX_BLOCK_SIZE),
                  "max_order": (0, MAX_SH_ORDER), "max_inputs": (1, MAX_INPUTS),
                  "max_queued_jobs": (1, 1 << 31), "max_input_bytes": (1, 1 << 62),
                  "max_request_bytes": (1024, 1 << 30)}
        return [f"limits.{k} must be in {lo}..{hi}, got {getattr(self, k)}"
                for k, (lo, hi) in bounds.items() if not lo <= getattr(self, k) <= hi]

    def for_jobfile(self) -> dict[str, int]:
        """The ``limits`` dict that :func:`avrcl.jobs.jobfile.job_from_dict` takes."""
        return {"max_resolution": self.max_resolution, "max_block_size": self.max_block_size,
                "max_order": self.max_order}


@dataclass(frozen=True)
class ServiceConfig:
    # [server]
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    state_dir: str = ""  # "" -> $AVRCL_STATE_DIR or ~/.local/state/avrcl
    database: str = ""  # "" -> STATE_DIR/jobs.sqlite; a path, sqlite:///PATH or postgresql://user@host:port/db
    token_file: str = ""  # "" -> STATE_DIR/token (created by `serve` when missing)
    token_env: str = "AVRCL_TOKEN"  # env var that, when set, overrides the token file
    data_roots: tuple[str, ...] = ()  # () -> the current directory
    allowed_hosts: tuple[str, ...] = ()  # Host header values accepted; () -> the bound address
    # [scheduler]
    executor: str = "local"  # local | dask | slurm | pbs
    workers: int = 2  # local pool processes; jobs for slurm/pbs
    threads_per_worker: int = 0  # POCL_MAX_PTHREAD_COUNT per local worker; 0 -> cores / workers
    pocl_cache_dir: str = ""  # "" -> STATE_DIR/pocl-cache; worker i uses .../worker-i
    dask_scheduler: str = ""  # "tcp://host:8786", or a scheduler file path
    max_attempts: int = 3  # per block, then the job fails
    lease_seconds: float = 30.0  # how long a claim lives without a heartbeat
    poll_seconds: float = 0.25  # driver loop / queue poll interval
    commit_interval: float = 1.0  # seconds between manifest commits while blocks finish
    fail_fast: bool = False  # stop claiming blocks once one has failed for good
    pipeline: str = "avrcl.jobs.pipeline"  # module with the stage functions (tests swap it)
    device: str = ""  # OpenCL device spec of the workers (as `avrcl --device`); "" -> the default choice
    # [cluster]: keyword arguments for dask_jobqueue.SLURMCluster / PBSCluster
    cluster: dict[str, Any] = field(default_factory=dict)
    limits: Limits = field(default_factory=Limits)
    source: str = ""  # the file this came from, for messages

    # ---- derived paths --------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        if self.state_dir:
            return Path(self.state_dir)
        env = os.environ.get("AVRCL_STATE_DIR")
        return Path(env) if env else Path.home() / ".local" / "state" / "avrcl"

    @property
    def database_target(self) -> Path | str:
        """The job database: an SQLite file's path, or a ``postgresql://`` URL as written
        (:func:`database_target`)."""
        return database_target(self.database, self.state_path, self.source)

    @property
    def database_path(self) -> Path:
        """The SQLite file (a PostgreSQL URL has none: :attr:`database_target`)."""
        target = self.database_target
        if not isinstance(target, Path):
            where = f"{self.source}: " if self.source else ""
            raise ConfigError(f"{where}[server] database is a PostgreSQL URL, not a file")
        return target

    @property
    def token_path(self) -> Path:
        return Path(self.token_file) if self.token_file else self.state_path / "token"

    @property
    def pocl_cache_path(self) -> Path:
        return Path(self.pocl_cache_dir) if self.pocl_cache_dir else self.state_path / "pocl-cache"

    @property
    def roots(self) -> tuple[Path, ...]:
        """Data roots as real paths (symlinks resolved)."""
        raw = self.data_roots or (os.getcwd(),)
        return tuple(Path(os.path.realpath(r)) for r in raw)

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"  # IPv6 literal
        return f"http://{host}:{self.port}"

    def with_(self, **changes: Any) -> ServiceConfig:
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def validate(self) -> ServiceConfig:
        where = f"{self.source}: " if self.source else ""
        if self.executor not in EXECUTORS:
            raise ConfigError(f"{where}executor must be one of {EXECUTORS}, got {self.executor!r}")
        if self.executor == "dask" and not self.dask_scheduler:
            raise ConfigError(f"{where}executor 'dask' needs dask_scheduler (an address or scheduler file)")
        self.database_target  # noqa: B018 (a scheme it does not know is refused here)
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"{where}port must be 0..65535, got {self.port}")
        for name in ("workers", "max_attempts"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{where}{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lease_seconds", "poll_seconds", "commit_interval"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{where}{name} must be > 0, got {getattr(self, name)}")
        if self.lease_seconds < 3 * self.poll_seconds:
            raise ConfigError(f"{where}lease_seconds must be at least 3 x poll_seconds")
        for problem in self.limits.problems():
            raise ConfigError(f"{where}{problem}")
        for r in self.roots:
            if not r.is_dir():
                raise ConfigError(f"{where}data root {r} is not a directory")
        return self


_SECTIONS = {
    "server": {"host", "port", "state_dir", "database", "token_file", "token_env", "data_roots",
               "allowed_hosts"},
    "scheduler": {"executor", "workers", "threads_per_worker", "pocl_cache_dir", "dask_scheduler",
                  "max_attempts", "lease_seconds", "poll_seconds", "commit_interval", "fail_fast",
                  "pipeline", "device"},
}
_PATH_KEYS = {"state_dir", "database", "token_file", "pocl_cache_dir"}
_SIZE_LIMITS = {"max_input_bytes", "max_request_bytes"}


def config_from_dict(d: dict[str, Any], base_dir: str | Path = ".", source: str = "") -> ServiceConfig:
    """A validated config from the TOML tables ``[server] [scheduler] [limits] [cluster]``."""
    where = f"{source}: " if source else ""
    base = Path(base_dir)
    extra = set(d) - set(_SECTIONS) - {"limits", "cluster"}
    if extra:
        raise ConfigError(f"{where}unknown section(s) {sorted(extra)}; allowed: "
                          f"{sorted([*_SECTIONS, 'limits', 'cluster'])}")
    kw: dict[str, Any] = {}
    types = {f.name: f.type for f in fields(ServiceConfig)}
    for section, keys in _SECTIONS.items():
        table = d.get(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{where}[{section}] must be a table")
        unknown = set(table) - keys
        if unknown:
            raise ConfigError(f"{where}[{section}]: unknown key(s) {sorted(unknown)}; allowed: {sorted(keys)}")
        for k, v in table.items():
            kw[k] = _coerce(k, v, types[k], where + f"[{section}] {k}")
            if k == "database" and kw[k]:
                target = database_target(kw[k], base, source)  # a URL stays as written
                kw[k] = kw[k] if isinstance(target, str) else str(_resolve(base, str(target)))
            elif k in _PATH_KEYS and kw[k]:
                kw[k] = str(_resolve(base, kw[k]))
    if kw.get("pipeline"):
        _check_pipeline(kw["pipeline"], where)
    if "data_roots" in kw:
        kw["data_roots"] = tuple(str(_resolve(base, r)) for r in kw["data_roots"])
    if "dask_scheduler" in kw and kw["dask_scheduler"] and "://" not in kw["dask_scheduler"]:
        kw["dask_scheduler"] = str(_resolve(base, kw["dask_scheduler"]))  # a scheduler file
    lim = d.get("limits", {})
    if not isinstance(lim, dict):
        raise ConfigError(f"{where}[limits] must be a table")
    lim_fields = {f.name for f in fields(Limits)}
    unknown = set(lim) - lim_fields
    if unknown:
        raise ConfigError(f"{where}[limits]: unknown key(s) {sorted(unknown)}; allowed: {sorted(lim_fields)}")
    lim_kw = {}
    for k, v in lim.items():
        try:
            lim_kw[k] = parse_size(v, f"limits.{k}") if k in _SIZE_LIMITS else _coerce(k, v, "int", where + k)
        except AvrclError as exc:
            raise ConfigError(f"{where}{exc}") from exc
    cluster = d.get("cluster", {})
    if not isinstance(cluster, dict):
        raise ConfigError(f"{where}[cluster] must be a table")
    cluster = _check_cluster(dict(cluster), base, where)
    return ServiceConfig(**kw, cluster=cluster, limits=Limits(**lim_kw), source=source).validate()


def _check_cluster(c: dict[str, Any], base: Path, where: str) -> dict[str, Any]:
    """The ``[cluster]`` keys avrcl reads itself (the others are dask-jobqueue's, checked
    by it when the cluster is made): ``jobs`` >= 1, ``adapt = {minimum, maximum}``
    (or ``minimum_jobs``/``maximum_jobs``), ``keep_seconds`` > 0, ``env`` a table of
    texts, ``pocl_cache_dir`` a path (relative: to the config's folder; one starting
    with ``$``, such as ``$TMPDIR/avrcl-pocl``, is expanded by the job's shell)."""
    if "jobs" in c and (type(c["jobs"]) is not int or c["jobs"] < 1):
        raise ConfigError(f"{where}[cluster] jobs must be an integer >= 1, got {c['jobs']!r}")
    if "adapt" in c:
        a = c["adapt"]
        allowed = {"minimum", "maximum", "minimum_jobs", "maximum_jobs", "interval", "wait_count"}
        if not isinstance(a, dict) or set(a) - allowed:
            raise ConfigError(f"{where}[cluster] adapt must be a table with keys from {sorted(allowed)}, got {a!r}")
    if "keep_seconds" in c and (type(c["keep_seconds"]) not in (int, float) or not c["keep_seconds"] > 0):
        raise ConfigError(f"{where}[cluster] keep_seconds must be a number > 0, got {c['keep_seconds']!r}")
    env = c.get("env", {})
    if not isinstance(env, dict) or not all(isinstance(v, str | int | float) for v in env.values()):
        raise ConfigError(f"{where}[cluster] env must be a table of NAME = \"value\", got {env!r}")
    bad = [k for k in env if not k.isidentifier()]
    if bad:
        raise ConfigError(f"{where}[cluster] env: {bad[0]!r} is not a variable name")
    pocl = c.get("pocl_cache_dir")
    if pocl and (not isinstance(pocl, str) or any(ch in pocl for ch in '"`\\\n')):
        raise ConfigError(f"{where}[cluster] pocl_cache_dir must be a path (no quotes or backslashes), got {pocl!r}")
    if pocl and not pocl.startswith("$"):  # "$TMPDIR/...": expanded on the node
        c["pocl_cache_dir"] = str(_resolve(base, pocl))
    return c


def database_target(value: str, state_dir: Path, source: str = "") -> Path | str:
    """What ``[server] database`` names: ``""`` STATE_DIR/jobs.sqlite; a path, or
    ``sqlite:///PATH`` (``sqlite:////abs/path`` for an absolute one, as SQLAlchemy writes
    them): that SQLite file; ``postgresql://user[:password]@host[:port]/dbname[?options]``
    (or ``postgres://``): that PostgreSQL database, the URL returned as written."""
    if not value:
        return state_dir / "jobs.sqlite"
    if "://" not in value:
        return Path(value).expanduser()
    scheme, rest = value.split("://", 1)
    if scheme.lower() in ("postgresql", "postgres"):
        return value
    where = f"{source}: " if source else ""
    if scheme.lower() == "sqlite":
        path = rest[1:] if rest.startswith("/") else rest
        if not path:
            raise ConfigError(f"{where}[server] database {value!r}: no file after sqlite:/// "
                              f"(sqlite:///jobs.sqlite, sqlite:////abs/jobs.sqlite)")
        return Path(path).expanduser()
    raise ConfigError(f"{where}[server] database: unknown scheme {scheme!r} (a path, sqlite:///PATH "
                      f"or postgresql://user@host:port/dbname)")


def _check_pipeline(name: str, where: str) -> None:
    """Refuse a ``[scheduler] pipeline`` module that cannot be found, at start-up rather
    than at the first job (``avrcl.pipeline`` moved to ``avrcl.jobs.pipeline``)."""
    import importlib.util

    try:
        found = importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        moved = " (the stage functions live in avrcl.jobs.pipeline)" if name == "avrcl.pipeline" else ""
        raise ConfigError(f"{where}[scheduler] pipeline: no module {name!r}{moved}")


def _coerce(key: str, v: Any, typ: Any, what: str) -> Any:
    t = str(typ)
    if t == "bool":
        if not isinstance(v, bool):
            raise ConfigError(f"{what} must be true or false, got {v!r}")
        return v
    if t == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{what} must be an integer, got {v!r}")
        return v
    if t == "float":
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(f"{what} must be a number, got {v!r}")
        return float(v)
    if t.startswith("tuple"):
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ConfigError(f"{what} must be a list of strings, got {v!r}")
        return tuple(v)
    if not isinstance(v, str):
        raise ConfigError(f"{what} must be a string, got {v!r}")
    return v


def _resolve(base: Path, p: str) -> Path:
    path = Path(p).expanduser()
    return path if path.is_absolute() else base / path


def load_config(path: str | Path | None = None) -> ServiceConfig:
    """The config from ``path``, else ``$AVRCL_SERVICE_CONFIG``, else the defaults."""
    if path is None:
        path = os.environ.get("AVRCL_SERVICE_CONFIG") or None
    if path is None:
        return ServiceConfig().validate()
    from .security import os_reason

    p = Path(path)
    try:
        with p.open("rb") as f:
            d = tomllib.load(f)
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: service config not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    # What the job file reader refuses too (avrcl.jobs.jobfile.read_job_table): a folder, bytes
    # that are not UTF-8, tables nested past the parser's recursion limit.
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read the service config: {os_reason(exc)}") from None
    except RecursionError:
        raise ConfigError(f"{p}: not a service config: tables or arrays nested too deeply") from None
    return config_from_dict(d, p.parent, source=str(p))
