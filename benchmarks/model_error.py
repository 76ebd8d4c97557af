"""Measured error of the stored SH model against the float64 reference (docs/model.md).

For three kinds of voxel (one segment; a bundle of 1000 nearly parallel segments; 1000
segments with isotropic tangents) under a world-fixed light (sampled path) and a
headlight (sampled path on hemisphere samples, and the exact Funk-Hecke path), the
additive channels area A, colour x area CA and optical depth tau are fitted to real SH
exactly as ``avrcl.voxelize.voxelizer.Voxelizer`` does (area and tau on even orders only; colour on
all orders, or even orders only under headlights), truncated with ``avrcl.core.sh.truncate``
and evaluated at ``--views`` Fibonacci-sphere directions as the contract says
(colour = CA / max(A, floor), floor = 1e-12 * 1.5 h^2, colour 0 where A <= floor;
opacity = 1 - exp(-max(tau, 0))). The reference is ``avrcl.voxelize.lighting.voxel_shade`` at the
same directions with the exact specular integral. View samples are shaded with the
1024-entry linear specular table, as the OpenCL kernel does (its own error, ~1e-5 of the
specular term, is far below every SH error here).

Error = RMS over the views of (reconstructed - exact) divided by the RMS of the exact
function, for colour, opacity and area. Kept = coefficients kept per channel (A, CA, tau)
by the truncation; coefficients are float64 here (the store's float32 rounding is ~1e-7).

The full cross product orders {2,4,8,16} x subdivisions {2,3,4} x tolerances
{0,1e-4,1e-3,1e-2} x fit {project, lstsq} goes to benchmarks/results/model_error.json;
stdout gets a Markdown table varying one knob at a time around the default
(order 8, k = 3, tol 1e-3, lstsq). About a minute on one core:

    .venv/bin/python benchmarks/model_error.py [--plot docs/img/model_error.png]
    .venv/bin/python benchmarks/model_error.py --smoke    # 100 views, orders 2 and 4, k 2 and 3
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import time
from pathlib import Path

import _common as C  # puts the repository on sys.path
import numpy as np

HERE = Path(__file__).resolve().parent

from avrcl.core import sh as shm  # noqa: E402
from avrcl.core.scene import Light, Material, Scene  # noqa: E402
from avrcl.core.sphere import hemisphere, octahedron_samples  # noqa: E402
from avrcl.voxelize.funk_hecke import funk_hecke_voxel  # noqa: E402
from avrcl.voxelize.lighting import voxel_shade  # noqa: E402

ORDERS = (2, 4, 8, 16)
SUBDIVISIONS = (2, 3, 4)
TOLERANCES = (0.0, 1e-4, 1e-3, 1e-2)
FITS = ("project", "lstsq")
DEFAULT = {"order": 8, "k": 3, "tol": 1e-3, "fit": "lstsq"}
H = 1.0  # voxel edge, world units
FLOOR = 1e-12 * 1.5 * H * H  # the contract's area floor for colour = CA / A
KERNEL_TABLE = 1024  # Scene.specular_table_size default, what the kernel interpolates

MATERIAL = Material(ambient=(0.1,) * 3, diffuse=(0.7,) * 3, specular=(0.3,) * 3, shininess=16.0)
AMBIENT = Light.ambient_light((0.2,) * 3)
SCENES = {
    "world": Scene(materials=(MATERIAL,), lights=(AMBIENT, Light.sun((1.0, 0.5, 0.8)))),
    "headlight": Scene(materials=(MATERIAL,), lights=(AMBIENT, Light.headlight())),
}


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit directions (golden-angle spiral), (n, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def voxels(rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    """Tangents, lengths and radii (world units, h = 1) of the three voxel kinds."""
    n = 1000
    lengths = rng.uniform(0.3, 1.0, n)
    radii = np.full(n, 1e-3)  # 1000 segments: tau ~ 0.9 side-on
    iso = rng.normal(size=(n, 3))
    # Bundle: polar angle from +z Rayleigh-distributed with sigma 3 degrees.
    th = np.radians(3.0) * np.sqrt(-2.0 * np.log(rng.uniform(size=n)))
    ph = rng.uniform(0, 2 * np.pi, n)
    bundle = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)
    one = rng.normal(size=(1, 3))
    return {
        "single": {"T": one, "l": np.array([1.0]), "r": np.array([0.05])},
        "bundle": {"T": bundle, "l": lengths, "r": radii},
        "random": {"T": iso, "l": lengths.copy(), "r": radii.copy()},
    }


def channels(v: dict[str, np.ndarray], views: np.ndarray, scene: Scene, table: int | None) -> np.ndarray:
    """(3, m): A, CA (grey), tau of a voxel at ``views``."""
    s = voxel_shade(v["T"], v["l"], v["r"], 0, views, scene, H, table_size=table)
    return np.stack([s.area, s.intensity[:, 0] * s.area, s.optical_depth])


def reconstruct(coeffs: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour, opacity and area at the views of ``basis`` from (3, nc) coefficients."""
    a, ca, tau = coeffs @ basis.T
    colour = np.where(a > FLOOR, ca / np.maximum(a, FLOOR), 0.0)
    return colour, -np.expm1(-np.maximum(tau, 0.0)), a


def rel_rms(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((x - ref) ** 2)) / np.sqrt(np.mean(ref**2)))


def fit_sampled(values: np.ndarray, k: int, order: int, fit: str, headlight: bool) -> np.ndarray:
    """(3, nc) dense coefficients as ``Voxelizer.coefficients`` computes them."""
    nc = shm.n_coeffs(order)
    even = shm.even_indices(order)
    out = np.zeros((3, nc))
    if headlight:  # every channel even in V: hemisphere samples, even orders
        out[:, even] = values @ shm.fit_matrix(k, order, fit, even=True)
    else:
        m_full = shm.fit_matrix(k, order, fit, even=False)
        out[0, even] = values[0] @ m_full[:, even]
        out[2, even] = values[2] @ m_full[:, even]
        out[1] = values[1] @ m_full
    return out


def score(coeffs: np.ndarray, tol: float, basis: np.ndarray, ref: dict[str, np.ndarray]) -> dict:
    mask = shm.truncate(coeffs, tol)
    colour, opacity, area = reconstruct(np.where(mask, coeffs, 0.0), basis)
    return {
        "colour": rel_rms(colour, ref["colour"]),
        "opacity": rel_rms(opacity, ref["opacity"]),
        "area": rel_rms(area, ref["area"]),
        "kept": [int(x) for x in mask.sum(axis=1)],
        "nc": int(coeffs.shape[1]),
    }


def run(n_views: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    vox = voxels(rng)
    views = fibonacci_sphere(n_views)
    bases = {L: shm.real_sh(views, L) for L in ORDERS}
    rows = []
    timing = {}
    for (vname, v), (lname, scene) in itertools.product(vox.items(), SCENES.items()):
        t0 = time.perf_counter()
        head = lname == "headlight"
        s = voxel_shade(v["T"], v["l"], v["r"], 0, views, scene, H)  # exact specular
        ref = {"colour": s.intensity[:, 0], "opacity": s.opacity, "area": s.area}
        for k in SUBDIVISIONS:
            full = octahedron_samples(k)
            samples = hemisphere(full) if head else full
            values = channels(v, samples.directions, scene, KERNEL_TABLE)
            for L, fit in itertools.product(ORDERS, FITS):
                c = fit_sampled(values, k, L, fit, head)
                for tol in TOLERANCES:
                    rows.append({"voxel": vname, "light": lname, "path": "sampled", "order": L,
                                 "k": k, "tol": tol, "fit": fit, **score(c, tol, bases[L], ref)})
        if head:
            for L in ORDERS:
                fh = funk_hecke_voxel(v["T"], v["l"], v["r"], np.zeros(len(v["l"]), int), scene, H, L)
                c = np.stack([fh.area, fh.colour_area[0], fh.optical_depth])
                for tol in TOLERANCES:
                    rows.append({"voxel": vname, "light": lname, "path": "funk-hecke", "order": L,
                                 "k": None, "tol": tol, "fit": "exact", **score(c, tol, bases[L], ref)})
        timing[f"{vname}/{lname}"] = time.perf_counter() - t0
    return {
        "description": __doc__.split("\n\n")[0],
        "views": n_views, "seed": seed, "h": H, "table_size_samples": KERNEL_TABLE,
        "voxels": {k: {"segments": len(v["l"])} for k, v in vox.items()},
        "default": DEFAULT, "rows": rows, "seconds": timing,
        "machine": platform.platform(), "python": platform.python_version(), "numpy": np.__version__,
    }


def _pick(rows: list[dict], **kw) -> dict:
    (r,) = [r for r in rows if all(r[a] == b for a, b in kw.items())]
    return r


def markdown(res: dict) -> str:
    """One knob at a time around the default, per voxel kind and light."""
    rows = res["rows"]
    d = DEFAULT
    knobs = [("order", L) for L in ORDERS] + [("k", k) for k in SUBDIVISIONS] + \
        [("tol", t) for t in TOLERANCES] + [("fit", f) for f in FITS]
    out = ["| voxel | light | path | L | k | tol | fit | colour err | opacity err | area err | kept A/CA/tau (of nc) |",
           "|---|---|---|---:|---:|---:|---|---:|---:|---:|---|"]
    seen = set()
    for vname in res["voxels"]:
        for lname in SCENES:
            paths = ["sampled"] + (["funk-hecke"] if lname == "headlight" else [])
            for path in paths:
                for knob, val in knobs:
                    cfg = {**d, knob: val}
                    if path == "funk-hecke":
                        if knob in ("k", "fit"):
                            continue
                        cfg.update(k=None, fit="exact")
                    key = (vname, lname, path, cfg["order"], cfg["k"], cfg["tol"], cfg["fit"])
                    if key in seen:
                        continue
                    seen.add(key)
                    r = _pick(rows, voxel=vname, light=lname, path=path, order=cfg["order"], k=cfg["k"],
                              tol=cfg["tol"], fit=cfg["fit"])
                    bold = "**" if cfg == {**d, **({"k": None, "fit": "exact"} if path != "sampled" else {})} else ""
                    kept = "/".join(str(x) for x in r["kept"])
                    out.append(
                        f"| {vname} | {lname} | {path} | {r['order']} | {r['k'] if r['k'] is not None else '-'} "
                        f"| {r['tol']:g} | {r['fit']} | {bold}{r['colour']:.1e}{bold} | {bold}{r['opacity']:.1e}{bold} "
                        f"| {r['area']:.1e} | {kept} ({r['nc']}) |")
    return "\n".join(out)


def markdown_orders(res: dict) -> str:
    """Colour / opacity error against order, untruncated (tol 0) and at tol 1e-3, k = 3."""
    rows = res["rows"]
    head = " | ".join(f"L={L}" for L in ORDERS)
    out = [f"| voxel | light | path, fit | tol | colour {head} | opacity {head} |",
           "|---|---|---|---:|" + "---:|" * (2 * len(ORDERS))]
    out[0] = out[0].replace(f"colour {head} | opacity {head}",
                            " | ".join(f"colour L={L}" for L in ORDERS) + " | "
                            + " | ".join(f"opacity L={L}" for L in ORDERS))
    for vname in res["voxels"]:
        for lname in SCENES:
            variants = [("sampled", f, 3) for f in FITS] + ([("funk-hecke", "exact", None)] if lname == "headlight" else [])
            for tol in (0.0, 1e-3):
                for path, fit, k in variants:
                    rs = [_pick(rows, voxel=vname, light=lname, path=path, order=L, k=k, tol=tol, fit=fit)
                          for L in ORDERS]
                    cells = [f"{r['colour']:.1e}" for r in rs] + [f"{r['opacity']:.1e}" for r in rs]
                    out.append(f"| {vname} | {lname} | {path}, {fit} | {tol:g} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["rows"]
    fig, axes = plt.subplots(2, 2, figsize=(9.5, 6.6), sharex=True, sharey=True)
    colours = {"single": "C0", "bundle": "C1", "random": "C2"}
    for i, tol in enumerate((0.0, 1e-3)):
        for j, lname in enumerate(SCENES):
            ax = axes[i, j]
            for vname, col in colours.items():
                for q, ls, mk in (("colour", "-", "o"), ("opacity", "--", "s")):
                    y = [_pick(rows, voxel=vname, light=lname, path="sampled", order=L, k=3, tol=tol,
                               fit="lstsq")[q] for L in ORDERS]
                    ax.plot(ORDERS, y, ls, marker=mk, color=col, label=f"{vname}, {q}")
                if lname == "headlight":
                    y = [_pick(rows, voxel=vname, light=lname, path="funk-hecke", order=L, tol=tol)["opacity"]
                         for L in ORDERS]
                    ax.plot(ORDERS, y, ":", marker="x", ms=8, color=col, label=f"{vname}, opacity (Funk-Hecke)")
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.set_xticks(ORDERS, [str(L) for L in ORDERS])
            ax.set_title(f"{lname} light, tol {tol:g} (sampled: k = 3, lstsq)", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("SH order L")
    for ax in axes[:, 0]:
        ax.set_ylabel(f"relative RMS error, {res['views']} views")
    handles, labels = axes[0, 1].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, ncol=3, loc="lower center")
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=20040)
    ap.add_argument("--out", type=Path, default=None, help="the JSON (default: model_error.json under --out-dir)")
    ap.add_argument("--plot", type=Path, default=None)
    args = C.parse_args(ap, {"views": 100})
    global ORDERS, SUBDIVISIONS
    if C.SMOKE:  # the cross product's size, not only the views, sets the time
        ORDERS, SUBDIVISIONS = (2, 4), (2, 3)
        DEFAULT.update(order=4)
    res = run(args.views, args.seed)
    args.out = args.out or C.OUT / "model_error.json"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(markdown(res))
    print()
    print(markdown_orders(res))
    if args.plot is not None:
        plot(res, args.plot)


if __name__ == "__main__":
    main()
