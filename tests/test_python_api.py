"""The public Python API (avrcl.preprocess, open_store, render, Scene, Camera): the README's
example runs, in-memory arrays make the store their .npy file makes, names and errors are the
job file's, and the pixels are those `avrcl render` writes."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import avrcl
from avrcl.api import PreprocessReport
from avrcl.cli import main as cli_main
from avrcl.core.camera import Camera
from avrcl.core.errors import SceneError
from avrcl.core.scene import Light, Material, Scene
from avrcl.core.segments import make_segments
from avrcl.jobs.jobfile import SETTINGS, JobError, load_job

README = Path(__file__).resolve().parents[1] / "README.md"


def _helix(n: int = 2000, turns: float = 4.0, shift: float = 0.0, type_: int = 0) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi * turns, n + 1)
    pts = np.stack([np.cos(t) + shift, np.sin(t), t / 10], axis=1)
    return make_segments(pts[:-1], pts[1:], radius=0.005, type_=type_)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _readme_example() -> tuple[str, str]:
    """The code block of the README's "From Python" section and the output block after it."""
    text = README.read_text()
    section = text.split("\n## From Python", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```(\w+)\n(.*?)```", section, flags=re.S)
    code = next(body for lang, body in blocks if lang == "python")
    printed = next(body for lang, body in blocks if lang == "text")
    return code, printed


def _without_comments(code: str) -> list[str]:
    return [re.sub(r"\s+#.*$", "", line) for line in code.splitlines()]


# ------------------------------------------------------------------------------ the example


@pytest.mark.opencl
def test_readme_example_runs_and_prints_what_it_says(tmp_path, monkeypatch, capsys):
    code, printed = _readme_example()
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)  # noqa: S102 - the README's own example
    assert capsys.readouterr().out == printed
    image = namespace["image"]
    assert image.dtype == np.float32 and image.shape == (48, 64, 4)
    assert image[..., :3].max() > 0.05  # the lines are there
    np.testing.assert_allclose(image[..., 3], 1.0, atol=1e-6)  # over the opaque default background
    assert sorted(p.name for p in tmp_path.iterdir()) == ["helix.avr", "helix.png"]  # nothing else written
    # docs/python-api.md shows the same example (its comments aside).
    docs = (README.parent / "docs" / "python-api.md").read_text().split("\n## Example", 1)[1]
    doc_code = re.search(r"```python\n(.*?)```", docs, flags=re.S).group(1)
    assert _without_comments(doc_code) == _without_comments(code)
    report = namespace["report"]
    assert isinstance(report, PreprocessReport) and report.output == "helix.avr"
    assert re.fullmatch(r"PreprocessReport\(output='helix.avr', blocks=1, segments=2000, seconds=\d+\.\d\d\)",
                        repr(report))


# ------------------------------------------------------------------------------ inputs


@pytest.mark.opencl
def test_arrays_make_the_store_their_npy_files_make(tmp_path):
    """Two line types, one from a file and one in memory, against both from files: every
    store file the same bytes; the arrays' .npy is gone afterwards."""
    a, b = _helix(1500), _helix(1200, turns=3, shift=0.5)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    settings = dict(resolution=24, block_size=16, order=4, workers=1)
    from_files = avrcl.preprocess({"velocity": tmp_path / "a.npy", "vorticity": str(tmp_path / "b.npy")},
                                  tmp_path / "files.avr", **settings)
    mixed = avrcl.preprocess({"velocity": tmp_path / "a.npy", "vorticity": b}, tmp_path / "mixed.avr", **settings)
    assert (mixed.blocks, mixed.segments) == (from_files.blocks, from_files.segments) == (from_files.blocks, 2700)
    files = _files(tmp_path / "files.avr")
    assert any(k.endswith(".npz") for k in files)
    assert _files(tmp_path / "mixed.avr") == files
    assert mixed.store.types == ["velocity", "vorticity"]
    # Only the inputs and the stores: the arrays' folder and the partitions are removed.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "b.npy", "files.avr", "mixed.avr"]


@pytest.mark.opencl
def test_cli_flags_and_python_keywords_make_the_same_store(tmp_path, capsys):
    np.save(tmp_path / "helix.npy", _helix(1000))
    assert cli_main(["preprocess", f"helix={tmp_path / 'helix.npy'}", "-o", str(tmp_path / "cli.avr"),
                     "--resolution", "20", "--order", "3", "--tolerance", "0.01", "--light", "headlight",
                     "--light", "ambient:0.3,0.3,0.3", "--workers", "1"]) == 0
    capsys.readouterr()
    avrcl.preprocess({"helix": _helix(1000)}, tmp_path / "api.avr", resolution=20, order=3, tolerance=0.01,
                     light=["headlight", "ambient:0.3,0.3,0.3"], workers=1)
    assert _files(tmp_path / "api.avr") == _files(tmp_path / "cli.avr")


@pytest.mark.opencl
def test_keep_parts_keeps_the_arrays_for_a_rerun(tmp_path):
    segs = _helix(800)
    first = avrcl.preprocess(segs, tmp_path / "h.avr", resolution=16, order=2, workers=1, keep_parts=True)
    arrays = tmp_path / "h.avr.parts.arrays"
    assert [p.name for p in arrays.iterdir()] == ["array0.npy"]
    assert np.array_equal(np.load(arrays / "array0.npy"), segs)
    assert first.store.types == ["array0"]  # an untyped array's line type: its position
    again = avrcl.preprocess(segs, tmp_path / "h.avr", resolution=16, order=2, workers=1)  # complete: resumed
    assert again.blocks == first.blocks
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.avr"]


@pytest.mark.opencl
def test_a_job_file_with_keywords_over_it(tmp_path):
    """`preprocess(None, job=...)` is `avrcl preprocess --job`; keywords win over the file's values,
    arrays replace its inputs; Light and Material objects, numpy numbers and six bounds are values."""
    np.save(tmp_path / "h.npy", _helix(600))
    job = tmp_path / "job.toml"
    job.write_text('[job]\noutput = "from-job.avr"\n[[inputs]]\npath = "h.npy"\ntype = "helix"\n'
                   '[grid]\nresolution = 12\n[sh]\norder = 2\n')
    r = avrcl.preprocess(None, job=job, order=np.int64(3), workers=1)
    assert r.output == str(tmp_path / "from-job.avr")
    assert r.store.sh_order == 3 and max(r.store.grid().shape) == 12 and r.store.types == ["helix"]
    r2 = avrcl.preprocess({"spiral": _helix(600)}, tmp_path / "kw.avr", job=job, workers=1,
                          materials=[Material(diffuse=(0.9, 0.2, 0.1))], lights=[Light.sun((1, 0, 0))],
                          bounds=np.array([-1.5, -1.5, -0.5, 1.5, 1.5, 3.0]))
    store = r2.store
    assert store.types == ["spiral"] and store.sh_order == 2 and max(store.grid().shape) == 12
    assert store.scene["materials"][0]["diffuse"] == [0.9, 0.2, 0.1]
    assert store.scene["lights"][0]["frame"] == "world" and store.scene["method_used"] == "sampled"
    assert store.grid().lo.tolist() == [-1.5, -1.5, -0.5]


def test_arrays_are_removed_when_the_job_fails(tmp_path):
    (tmp_path / "taken.avr").write_text("a file, not a store folder")
    with pytest.raises(SceneError, match="exists and is not a folder"):
        avrcl.preprocess(_helix(100), tmp_path / "taken.avr", resolution=16)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.avr"]


@pytest.mark.parametrize(("bad", "words"), [
    ([1, 2, 3], "input 0 is a int, neither a path nor a segment array"),
    (np.zeros((5, 7), np.float32), "not of segments: pack them with avrcl.make_segments"),
])
def test_an_input_neither_path_nor_segments_is_a_type_error(tmp_path, bad, words):
    with pytest.raises(TypeError, match=re.escape(words)):
        avrcl.preprocess(bad, tmp_path / "x.avr")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ names and errors


def test_an_unknown_keyword_is_a_type_error_naming_close_matches(tmp_path):
    with pytest.raises(TypeError, match=r"unexpected keyword argument 'resolutoin'; did you mean 'resolution'\?"):
        avrcl.preprocess(_helix(10), tmp_path / "x.avr", resolutoin=32)
    with pytest.raises(TypeError, match=r"'blocksize'; did you mean 'block_size'"):
        avrcl.preprocess(_helix(10), tmp_path / "x.avr", blocksize=16)
    with pytest.raises(TypeError, match=r"render\(\) got an unexpected keyword argument 'view_direction'; "
                                        r"did you mean 'view_dir'"):
        avrcl.render(tmp_path / "x.avr", view_direction=(1, 0, 0))
    with pytest.raises(TypeError, match="'preset' twice"):
        avrcl.preprocess(_helix(10), tmp_path / "x.avr", preset="spirals", scene="spirals")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("keywords", "toml"), [
    ({"resolution": 5000}, "[grid]\nresolution = 5000\n"),
    ({"order": 40, "fit": "exact"}, '[sh]\norder = 40\nfit = "exact"\n'),
    ({"memory_cap": "lots"}, '[resources]\nmemory_cap = "lots"\n'),
    ({"lights": [{"kind": "directional", "direction": [0, 0, 0]}]},
     '[[scene.lights]]\nkind = "directional"\ndirection = [0, 0, 0]\n'),
])
def test_an_invalid_value_is_refused_in_the_job_files_words(tmp_path, keywords, toml):
    job = tmp_path / "job.toml"
    job.write_text(f'[[inputs]]\npath = "array0.npy"\n{toml}')
    with pytest.raises(JobError) as from_file:
        load_job(job)
    with pytest.raises(JobError) as from_python:
        avrcl.preprocess(_helix(10), tmp_path / "x.avr", **keywords)
    assert from_python.value.problems == from_file.value.problems
    assert str(from_python.value).startswith("avrcl.preprocess: ")
    assert str(from_python.value).removeprefix("avrcl.preprocess: ") == str(from_file.value).removeprefix(f"{job}: ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.toml"]  # nothing written


def test_every_job_table_key_is_a_keyword_of_its_table():
    from avrcl.jobs.model import JobModel

    for table in ("job", "grid", "scene", "sh", "resources"):
        for key in JobModel.model_fields[table].annotation.model_fields:
            assert SETTINGS[key] == table
    assert SETTINGS["block_size"] == "grid" and SETTINGS["order"] == "sh" and SETTINGS["workers"] == "resources"


# ------------------------------------------------------------------------------ render


@pytest.mark.opencl
def test_render_makes_the_pixels_avrcl_render_writes(tmp_path, capsys):
    from avrcl.io.imageio import read_png, to_srgb8

    report = avrcl.preprocess({"helix": _helix(1500)}, tmp_path / "h.avr", resolution=24, order=4, workers=1)
    flags = ["--size", "40x30", "--view-dir", "1,0.2,0.3", "--type", "helix:scale=0.5,tint=1:0.5:0.2",
             "--background", "0.1,0.1,0.2", "--step", "0.4"]
    assert cli_main(["render", report.output, "-o", str(tmp_path / "cli.png"), *flags]) == 0
    image = avrcl.render(report.store, size=(40, 30), view_dir=(1, 0.2, 0.3),
                         styles={"helix": {"scale": 0.5, "tint": (1, 0.5, 0.2)}}, background=(0.1, 0.1, 0.2),
                         step=0.4, output=tmp_path / "api.png")
    assert image.shape == (30, 40, 4) and image.dtype == np.float32
    cli_pixels, meta = read_png(tmp_path / "cli.png")
    assert np.abs(to_srgb8(image).astype(int) - cli_pixels.astype(int)).max() <= 1  # 1/255
    api_pixels, api_meta = read_png(tmp_path / "api.png")
    assert np.array_equal(api_pixels, to_srgb8(image))
    assert api_meta["camera"] == meta["camera"] and api_meta["settings"] == meta["settings"]
    # The recorded camera, as an avrcl.Camera or through like=, gives the same image again.
    camera = avrcl.Camera.from_dict(meta["camera"])
    again = avrcl.render(tmp_path / "h.avr", camera=camera, like=tmp_path / "cli.png")
    np.testing.assert_allclose(again, image, atol=1e-6)
    with pytest.raises(TypeError, match="camera= is a whole camera"):
        avrcl.render(report.store, camera=camera, eye=(1, 2, 3))


def test_avrcl_render_is_the_module_and_the_function():
    import avrcl.render as module
    from avrcl.render import Renderer

    assert avrcl.render is module and callable(avrcl.render) and Renderer is module.Renderer
    params = inspect.signature(avrcl.render).parameters
    assert list(params)[:2] == ["store", "size"] and params["size"].kind is inspect.Parameter.KEYWORD_ONLY
    assert avrcl.Scene is Scene and avrcl.Camera is Camera
    for f in (avrcl.preprocess, avrcl.open_store, avrcl.api.render):
        doc = inspect.getdoc(f)
        assert all(s in doc for s in ("Parameters\n---", "Returns\n---", "Raises\n---", "Examples\n---")), f


def test_importing_avrcl_needs_no_numpy():
    code = "import sys, avrcl; avrcl.__version__; print('numpy' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
