"""Property-based fuzzing of the job-file parser: any table or text is a JobSpec or a SceneError.

Three generators: (1) well-typed job tables drawn from the documented ranges, which must
parse and keep every value; (2) tables whose every key may hold a value of any JSON/TOML
type (nested lists and tables, NaN, Inf, huge integers, odd strings), which must parse or
raise :class:`~avrcl.core.errors.SceneError` (never TypeError, ValueError, OverflowError...);
(3) TOML text, valid and mutated, through :func:`load_job`, whose errors must name the
file. Hypothesis runs derandomized without a database, so failures reproduce. Bugs found
are pinned as strict xfails at the end; :data:`KNOWN_BUGS` lets the any-type generator
keep covering the rest meanwhile (each entry is one xfail test; remove both together).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from avrcl.core.errors import SceneError
from avrcl.core.scene import (
    MAX_LIGHTS,
    MAX_MATERIALS,
    MAX_SH_ORDER,
    MAX_SPECULAR_TABLE_SIZE,
    MAX_SUBDIVISIONS,
)
from avrcl.jobs.jobfile import JobSpec, job_from_dict, load_job, parse_size
from avrcl.jobs.model import MAX_INPUTS, MAX_RESOLUTION, JobError, JobModel, key_path

FUZZ = settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

#: (exception type, regexp on "file:function" of the frame that raised, regexp on the
#: message) of the bugs pinned at the end of this file; the any-type tests accept these
#: and nothing else.
KNOWN_BUGS: list[tuple[type[BaseException], str, str]] = []  # all fixed


def _raised_in(exc: BaseException) -> str:
    """"file:function" of the innermost frame of ``exc``'s traceback."""
    tb = exc.__traceback__
    where = ""
    while tb is not None:
        where = f"{Path(tb.tb_frame.f_code.co_filename).name}:{tb.tb_frame.f_code.co_name}"
        tb = tb.tb_next
    return where


def _known_bug(exc: BaseException) -> bool:
    where = _raised_in(exc)
    return any(isinstance(exc, t) and re.search(w, where) and re.search(m, str(exc))
               for t, w, m in KNOWN_BUGS)


# --------------------------------------------------------------------------- generators

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)
rgb = st.lists(st.floats(0, 2), min_size=3, max_size=3)
names = st.text(st.characters(min_codepoint=48, max_codepoint=122, categories=["L", "Nd"]), min_size=1, max_size=8)


@st.composite
def valid_jobs(draw: st.DrawFn) -> dict[str, Any]:
    n_in = draw(st.integers(1, 3))
    types = draw(st.lists(names, min_size=n_in, max_size=n_in, unique=True))
    inputs = [{"path": f"in{i}.npy", "type": t} for i, t in enumerate(types)]
    for item in inputs:
        if draw(st.booleans()):
            item["radius"] = draw(st.floats(1e-9, 1e3))
    lo = draw(st.lists(finite, min_size=3, max_size=3))
    d: dict[str, Any] = {
        "job": {"name": draw(names), "output": "out.avr"},
        "inputs": inputs,
        "grid": {"resolution": draw(st.integers(1, 2048)), "block_size": draw(st.integers(1, 128)),
                 "levels": draw(st.lists(st.integers(1, 2048), max_size=3))},
        "scene": {"materials": [{"ambient": draw(rgb), "diffuse": draw(rgb), "specular": draw(rgb),
                                 "shininess": draw(st.floats(0, 1000))} for _ in types],
                  "lights": draw(st.lists(st.sampled_from([
                      {"kind": "ambient", "color": [0.2, 0.2, 0.2]},
                      {"kind": "directional", "frame": "eye", "direction": [0, 0, 1], "color": [1, 1, 1]},
                      {"kind": "directional", "frame": "world", "direction": [0.3, -1, 2], "color": [1, 0.5, 0]},
                  ]), min_size=1, max_size=3)),
                  "precision": draw(st.sampled_from(["float32", "float16"]))},
        "sh": {"order": draw(st.integers(0, MAX_SH_ORDER)), "subdivisions": draw(st.integers(0, 5)),
               "tolerance": draw(st.floats(0, 0.999)), "fit": draw(st.sampled_from(["project", "lstsq"]))},
        "resources": {"memory_cap": draw(st.sampled_from(["64MiB", "1GiB", "512 MB", 1 << 30, "2.5g"])),
                      "workers": draw(st.integers(1, 64)), "skip_invalid": draw(st.booleans())},
    }
    if draw(st.booleans()):
        d["grid"]["bounds"] = [lo, [x + draw(st.floats(1e-3, 1e3)) for x in lo]]
    return d


@FUZZ
@given(d=valid_jobs())
def test_valid_tables_parse_and_keep_their_values(tmp_path_factory: pytest.TempPathFactory,
                                                  d: dict[str, Any]) -> None:
    base = tmp_path_factory.mktemp("job")
    job = job_from_dict(d, base)
    assert isinstance(job, JobSpec)
    assert job.grid.resolution == d["grid"]["resolution"] and job.grid.block_size == d["grid"]["block_size"]
    assert job.grid.levels == tuple(d["grid"]["levels"])
    assert job.scene.line_types == tuple(i["type"] for i in d["inputs"])
    assert [i.path for i in job.inputs] == [str(base / i["path"]) for i in d["inputs"]]
    assert job.output == str(base / "out.avr")
    assert job.scene.sh.order == d["sh"]["order"] and job.resources.workers == d["resources"]["workers"]
    if "bounds" in d["grid"]:
        # Bounds are float() of the given numbers: exact.
        assert job.grid.bounds == tuple(tuple(float(x) for x in c) for c in d["grid"]["bounds"])
    # The same table through TOML text and load_job gives the same job.
    path = base / "job.toml"
    path.write_text(tomli_w.dumps(d))
    assert load_job(path) == job


anything = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=12)
    | st.sampled_from(["", "1e999", "9" * 400, "nan", "-1", "1GiB", "../../etc/passwd", "spirals", "eye"]),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=12,
)


def _maybe(draw: st.DrawFn, good: Any) -> Any:
    """The good value most of the time, else anything at all."""
    return good if draw(st.integers(0, 3)) else draw(anything)


@st.composite
def any_jobs(draw: st.DrawFn) -> Any:
    """Job tables whose keys hold valid values or arbitrary ones, at every depth."""
    if not draw(st.integers(0, 20)):
        return draw(anything)
    good = draw(valid_jobs())
    out: dict[str, Any] = {}
    for section, table in good.items():
        if isinstance(table, dict):
            t = {k: _maybe(draw, v) for k, v in table.items()}
            if section == "scene":
                for k in ("materials", "lights"):
                    if isinstance(t.get(k), list):
                        t[k] = [_maybe(draw, {kk: _maybe(draw, vv) for kk, vv in m.items()})
                                if isinstance(m, dict) else m for m in t[k]]
                if draw(st.booleans()):
                    t["preset"] = draw(st.sampled_from(["spirals", "dark-current", "abc-flow", "nope"]))
            if not draw(st.integers(0, 8)):
                t[draw(st.text(max_size=6))] = draw(anything)  # an unknown key
            out[section] = _maybe(draw, t)
        else:
            out[section] = [_maybe(draw, {k: _maybe(draw, v) for k, v in item.items()}) for item in table]
    if not draw(st.integers(0, 8)):
        del out[draw(st.sampled_from(sorted(out)))]
    return out


@FUZZ
@given(d=any_jobs())
def test_any_table_parses_or_raises_scene_error(d: Any) -> None:
    try:
        job = job_from_dict(d, "/data")
    except SceneError as exc:
        assert str(exc)  # the message says what is wrong
        return
    except Exception as exc:
        if _known_bug(exc):
            return
        raise
    assert isinstance(job, JobSpec)
    # What parsed is sane: the checks downstream code relies on hold.
    assert 1 <= job.grid.resolution <= 2048 and 1 <= job.grid.block_size <= 128
    assert job.resources.memory_cap > 0 and job.resources.workers >= 1
    assert all(isinstance(i.path, str) and i.path for i in job.inputs)
    assert all(i.radius is None or (math.isfinite(i.radius) and i.radius > 0) for i in job.inputs)
    # Every size the job asks for is bounded, and has the type downstream code computes with.
    sc = job.scene
    assert type(sc.specular_table_size) is int and 16 <= sc.specular_table_size <= MAX_SPECULAR_TABLE_SIZE
    assert type(sc.sh.order) is int and 0 <= sc.sh.order <= MAX_SH_ORDER
    assert type(sc.sh.subdivisions) is int and 0 <= sc.sh.subdivisions <= MAX_SUBDIVISIONS
    assert len(job.grid.levels) <= 8 and all(1 <= lv <= MAX_RESOLUTION for lv in job.grid.levels)
    assert len(job.inputs) <= MAX_INPUTS and len(sc.materials) <= MAX_MATERIALS and len(sc.lights) <= MAX_LIGHTS
    assert type(job.resources.skip_invalid) is bool and job.resources.memory_cap <= 1 << 40


@FUZZ
@given(d=valid_jobs(), edits=st.lists(st.tuples(st.integers(0, 1 << 16), st.sampled_from(
    list("[]{}=\"'.,#\n \\") + ["inf", "nan", "-", "[[", "]]", "\x00", "\u00e9", "0x", "1e999"])),
    min_size=1, max_size=5))
def test_toml_text_loads_or_raises_scene_error_naming_the_file(tmp_path_factory: pytest.TempPathFactory,
                                                               d: dict[str, Any],
                                                               edits: list[tuple[int, str]]) -> None:
    text = tomli_w.dumps(d)
    for pos, s in edits:
        i = pos % (len(text) + 1)
        text = text[:i] + s + text[i + 1:]
    path = tmp_path_factory.mktemp("toml") / "job.toml"
    path.write_text(text, encoding="utf-8")
    try:
        load_job(path)
    except SceneError as exc:
        assert str(path) in str(exc)
    except Exception as exc:
        if not _known_bug(exc):
            raise


#: (section, key) of every integer and boolean a job holds, and a valid value of each.
INT_KEYS = {("grid", "resolution"): 16, ("grid", "block_size"): 8, ("scene", "specular_table_size"): 64,
            ("sh", "order"): 4, ("sh", "subdivisions"): 1, ("sh", "max_coeffs"): 9,
            ("resources", "max_open_files"): 16, ("resources", "workers"): 1}
BOOL_KEYS = {("resources", "skip_invalid"): False}
not_an_int = (st.floats(allow_nan=True) | st.text(max_size=6) | st.booleans()
              | st.integers(-(2**70), 2**70).map(str) | st.lists(st.integers(0, 9), max_size=2))
not_a_bool = st.integers() | st.text(max_size=6) | st.floats() | st.sampled_from(["false", "true", "0", "no"])


@FUZZ
@given(where=st.sampled_from(sorted(INT_KEYS) + sorted(BOOL_KEYS)), data=st.data())
def test_no_text_or_float_where_an_integer_or_boolean_is_meant(where: tuple[str, str], data: st.DataObject) -> None:
    """Strict types: the value is refused (never coerced) and the message names its key path."""
    value = data.draw(not_a_bool if where in BOOL_KEYS else not_an_int)  # 2.0 too: no point in an integer
    d = _table(**{f"{where[0]}__{where[1]}": value})
    with pytest.raises(JobError) as info:
        job_from_dict(d, "/data", where="fuzz.toml")
    assert [key_path(loc) for loc, _ in info.value.problems] == [".".join(where)]
    assert str(info.value).startswith(f"fuzz.toml: {'.'.join(where)}: Input should be a valid")


@FUZZ
@given(where=st.sampled_from(sorted(INT_KEYS)), delta=st.integers(1, 2**70), below=st.booleans())
def test_integers_out_of_bounds_name_the_key_and_the_bound(where: tuple[str, str], delta: int, below: bool) -> None:
    """The bounds the schema states (/openapi.json) are the bounds enforced, with the same words."""
    section, key = where
    schema = JobModel.model_json_schema()["$defs"]
    prop = schema[{"grid": "GridTable", "scene": "SceneTable", "sh": "SHTable",
                   "resources": "ResourcesTable"}[section]]["properties"][key]
    prop = next((p for p in prop.get("anyOf", [prop]) if p.get("type") == "integer"), prop)
    value = prop["minimum"] - delta if below else prop["maximum"] + delta
    with pytest.raises(JobError) as info:
        job_from_dict(_table(**{f"{section}__{key}": value}), "/data")
    [(loc, msg)] = info.value.problems
    assert key_path(loc) == f"{section}.{key}"
    assert str(prop["minimum"] if below else prop["maximum"]) in msg and str(value) in msg


@FUZZ
@given(depth=st.integers(33, 3000), kind=st.sampled_from(["array", "inline", "header"]))
def test_deeply_nested_toml_is_a_scene_error_naming_the_file(tmp_path_factory: pytest.TempPathFactory, depth: int,
                                                            kind: str) -> None:
    text = {"array": "x = " + "[" * depth + "]" * depth,
            "inline": "x = " + "{a = " * depth + "1" + "}" * depth,
            "header": "[" + ".".join(["a"] * depth) + "]"}[kind]
    path = tmp_path_factory.mktemp("deep") / "job.toml"
    path.write_text(text + "\n[[inputs]]\npath = 'a.npy'\n", encoding="utf-8")
    with pytest.raises(SceneError, match=f"^{re.escape(str(path))}: .*nested"):
        load_job(path)


def test_missing_job_file(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="not found"):
        load_job(tmp_path / "nope.toml")


def test_binary_job_file_is_a_scene_error(tmp_path: Path) -> None:
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00[job]\n")
    with pytest.raises(SceneError, match=re.escape(str(p))):
        load_job(p)


@FUZZ
@given(v=st.one_of(st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=20), st.booleans(),
                   st.sampled_from(["9" * 400, "1e3", "1.5GiB", "0.0001", " 12 kib ", "7tb"])))
def test_parse_size_returns_a_positive_int_or_raises_scene_error(v: Any) -> None:
    try:
        n = parse_size(v)
    except SceneError:
        return
    except OverflowError as exc:
        if not _known_bug(exc):
            raise
        return
    assert isinstance(n, int) and n > 0


# --------------------------------------------------------------------------- bugs found


def _table(**over: Any) -> dict[str, Any]:
    """A minimal job table with ``section__key=value`` overrides."""
    d: dict[str, Any] = {"inputs": [{"path": "a.npy"}]}
    for key, value in over.items():
        section, _, name = key.partition("__")
        d.setdefault(section, {})[name] = value
    return d


def _bug(table: dict[str, Any], exc: type[BaseException], reason: str) -> Any:
    """A table that once raised ``exc`` (for ``reason``) instead of SceneError: fixed by
    job_from_dict's boundary, kept as a regression case."""
    return pytest.param(table, id=f"was-{exc.__name__}")


@pytest.mark.parametrize("table", [
    _table(scene__materials=[3]),
    _table(sh__order=[8]),
    _table(scene__preset={"a": 1}),
    _table(grid__bounds=[[0, 0, 0], [1, 1]]),
    _table(resources__memory_cap="1e9"),
    _bug(_table(scene__materials=[{"diffuse": "red"}]), ValueError,
         "core.scene.vec3 catches TypeError only; float('r') raises ValueError"),
    _bug(_table(scene__lights=[{"kind": "ambient", "color": ["a", "b", "c"]}]), ValueError,
         "core.scene.vec3 catches TypeError only; float('a') raises ValueError"),
    _bug(_table(scene__materials=[{"shininess": "shiny"}]), ValueError,
         "Material.__post_init__: float(shininess) unguarded"),
    _bug(_table(sh__order="eight"), ValueError,
         "SHSettings.__post_init__: int(order) unguarded, and job_from_dict catches TypeError only"),
    _bug(_table(scene__specular_table_size="big"), ValueError,
         "scene_from_dict: int(specular_table_size) unguarded"),
    _bug(_table(job__output=5), TypeError, "job_from_dict passes job.output unchecked to Path()"),
    _bug(_table(job__workdir=["a"]), TypeError, "job_from_dict passes job.workdir unchecked to Path()"),
    _bug({"inputs": [{"path": "a.npy", "type": {"x": 1}}]}, TypeError,
         "job_from_dict: inputs[].type is not checked to be a string (dict.fromkeys of a dict)"),
    _bug(_table(grid__levels=3), TypeError, "job_from_dict iterates grid.levels without checking it is a list"),
    _bug(_table(resources__memory_cap="9" * 400), OverflowError,
         "parse_size: int(float('9'*400)) overflows; check math.isfinite before int()"),
])
def test_bad_field_types_are_scene_errors(table: dict[str, Any]) -> None:
    with pytest.raises(SceneError):
        job_from_dict(table, "/data")
