"""Targets table and plots from ``benchmarks/results/*.json`` (no measuring here).

Writes ``results/summary.md`` (each target: the measured ratio or time, met or
missed, the load average it was measured under) and the plots of
``docs/performance.md``: ``docs/img/perf_scaling.png`` (preprocess time and store size
against segment count, the paper's Figure 8) and ``docs/img/perf_render.png`` (time
per 512x512 frame against segment count, AVR against VTK lines and tubes, the
paper's Figure 9), ``docs/img/perf_frame.png`` (a frame's stages before and after
issue 18's eighth round, ``render_frame_round8.json``, else the seventh's or fourth's) and
``docs/img/perf_peers.png`` (avrcl's wall time over ``tckmap -tod``'s, run by run, from
every ``peers*.json`` at 10^7 segments).

    python benchmarks/report.py
    python benchmarks/report.py --smoke    # the same into a temporary folder (or --out-dir)

With ``--out-dir`` (or ``--smoke``) the summary and the plots go there instead, so a
check never rewrites the committed ones; ``--results-dir`` reads other JSON files.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import _common as C

#: Where the plots go (docs/img, or the --out-dir of main) and the JSON is read from.
IMG = C.ROOT / "docs" / "img"
SOURCE = C.RESULTS


def load(name: str) -> dict[str, Any] | None:
    p = SOURCE / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def jobs() -> list[dict[str, Any]]:
    rows = []
    for name in ("job", "job_1e8"):
        d = load(name)
        if d:
            rows += d["results"]
    return sorted({r["segments"]: r for r in rows}.values(), key=lambda r: r["segments"])


def renders() -> list[dict[str, Any]]:
    rows = []
    for name in ("render", "render_1e8"):
        d = load(name)
        if d:
            rows += d["results"]
    return sorted({r["segments"]: r for r in rows}.values(), key=lambda r: r["segments"])


def med(x: Any) -> float:
    return float(x["median"]) if isinstance(x, dict) else float(x)


def plot_scaling(rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["segments"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    a.loglog(n, [med(r["wall_s"]) for r in rows], "o-", label="whole job (wall)")
    a.loglog(n, [med(r["seconds_partition"]) for r in rows], "s--", label="partition")
    a.loglog(n, [med(r["seconds_voxelize"]) for r in rows], "^--", label="voxelize (2 workers)")
    a.axhline(180, color="grey", lw=0.8, ls=":")
    a.text(n[0], 190, "3 min target (at 10^7)", fontsize=8, color="grey")
    a.set_xlabel("segments")
    a.set_ylabel("seconds")
    a.set_title("Preprocessing time, dark-current, 256^3")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    b.loglog(n, [r["input_bytes"] / 1e6 for r in rows], "o--", label="input segments (32 B each)")
    b.loglog(n, [r["store_bytes"] / 1e6 for r in rows], "s-", label="AVR store (default settings)")
    b.set_xlabel("segments")
    b.set_ylabel("MB")
    b.set_title("Storage")
    b.grid(True, which="both", alpha=0.3)
    b.legend(fontsize=8)
    IMG.mkdir(parents=True, exist_ok=True)
    fig.savefig(IMG / "perf_scaling.png", dpi=110)
    plt.close(fig)


def plot_render(rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2), constrained_layout=True)

    def series(get):
        xs, ys = [], []
        for r in rows:
            try:
                y = get(r)
            except (KeyError, TypeError):
                continue
            if y is not None and math.isfinite(y):
                xs.append(r["segments"])
                ys.append(y)
        return xs, ys

    for label, get, style in (
        ("AVR frame (evaluate + ray cast)", lambda r: med(r["avr"]["frame_ms"]), "o-"),
        ("AVR ray casting only", lambda r: med(r["avr"]["raycast_ms"]), "o:"),
        ("VTK lines (EGL, llvmpipe)", lambda r: med(r["lines"]["frame_ms"]), "s-"),
        ("VTK tubes, 4 sides", lambda r: med(r["tubes"]["frame_ms"]), "^-"),
    ):
        xs, ys = series(get)
        if xs:
            ax.loglog(xs, ys, style, label=label)
    capped = [r["segments"] for r in rows if isinstance(r.get("tubes"), dict) and "skipped" in r["tubes"]]
    if capped:
        ax.text(0.98, 0.02, f"tubes not built at >= {min(capped):.0e} segments (--tube-max)",
                transform=ax.transAxes, ha="right", va="bottom", fontsize=7, color="grey")
    ax.set_xlabel("segments")
    ax.set_ylabel("ms per 512x512 frame (median)")
    ax.set_title("Render time after loading, dark-current")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(IMG / "perf_render.png", dpi=110)
    plt.close(fig)


def verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("met" if ok else "**missed**")


def summary() -> str:
    rows: list[list[Any]] = []
    light = load("light")
    if light:
        for r in light["results"]:
            ratio = r.get("ratio_kernel_over_c")
            rows.append([f"lighting kernel / C loop ({r['scene']}, {r['dtype']})", ">= 0.8", ratio,
                         verdict(ratio is not None and ratio >= 0.8), _load1(light["machine"])])
    proj = load("projection")
    if proj:
        for r in proj["results"]:
            rows.append([f"projection / numpy matmul ({r.get('scene', 'headlight')}, block {tuple(r['block'])}, {r['voxels']} voxels)", ">= 0.7",
                         r["ratio_library_over_matmul"], verdict(r["ratio_library_over_matmul"] >= 0.7),
                         r["loadavg"][0]])
    part = load("partition")
    if part:
        for r in part["results"]:
            for mode in ("with_bounds_pass", "bounds_given"):
                e = r[mode]
                under = e["peak_rss_bytes"] <= r["memory_cap_bytes"]
                rows.append([f"partition / plain copy ({C.n_label(r['segments'])}, {mode}); peak RSS "
                             f"{e['peak_rss_bytes'] / 2**20:.0f} MiB vs cap {r['memory_cap_bytes'] / 2**20:.0f}",
                             ">= 0.5, under cap", e["ratio_copy_over_partition"],
                             verdict(e["ratio_copy_over_partition"] >= 0.5 and under), r["loadavg"][0]])
    fh = load("funk_hecke")
    if fh:
        for name, s in fh["scenes"].items():
            err_ok = all(a <= b * 1.0001 for a, b in zip(s["funk_hecke"]["rel_rms_error"]["median"],
                                                         s["sampled"]["rel_rms_error"]["median"], strict=True))
            rows.append([f"Funk-Hecke / sampled ({name}), error {'<=' if err_ok else '>'} sampled", ">= 10",
                         s["speedup_median"], verdict(s["speedup_median"] >= 10 and err_ok), _load1(fh.get("machine", {}))])
    for r in jobs():
        if r["segments"] == 10_000_000:
            w = med(r["wall_s"])
            rows.append(["whole job, 10M dark-current, 256^3, s", "< 180", w, verdict(w < 180), r["loadavg"][0]])
    rl = load("render_load")
    if rl:
        for r in rl["results"]:
            if r.get("variant") == "after" and r.get("verify"):
                ms = med(r["fresh_open_to_image_ms"])
                rows.append([f"open store -> first 512x512 image, fresh process, {Path(r['store']).name} "
                             "(bench_render_load), ms", "< 1000", ms, verdict(ms < 1000), r["loadavg"][0]])
    for r in renders():
        av, li = r.get("avr"), r.get("lines")
        if av:
            rows.append([f"open store -> first 512x512 image, {C.n_label(r['segments'])}, ms", "< 1000",
                         av["first_frame_ms"], verdict(av["first_frame_ms"] < 1000), r["loadavg"][0]])
            rows.append([f"AVR frame, {C.n_label(r['segments'])}, ms (after load)", "< 1000",
                         med(av["frame_ms"]), verdict(med(av["frame_ms"]) < 1000), r["loadavg"][0]])
        if av and li and "frame_ms" in li and r["segments"] >= 1_000_000:
            ratio = med(li["frame_ms"]) / med(av["frame_ms"])
            rows.append([f"VTK lines frame / AVR frame, {C.n_label(r['segments'])}", "> 1", ratio,
                         verdict(ratio > 1), r["loadavg"][0]])
    return C.md_table(["target", "wanted", "measured", "verdict", "load (1 min)"], rows)


def _load1(machine: dict[str, Any]) -> Any:
    """The 1-minute load average a result recorded (older files: ``loadavg_1min``)."""
    if machine.get("loadavg"):
        return machine["loadavg"][0]
    return machine.get("loadavg_1min", "not recorded")


def plot_frame(doc: dict[str, Any]) -> None:
    """A frame's stages before and after, per store, from a ``bench_render_load.py --before
    C --frames N`` run (``render_frame_round8.json``, else round 7's or 4's): evaluation and ray casting stacked,
    the whole frame's median above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in doc["results"] if "variant" in r and r.get("frame_ms")]
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(6.5, 3.8), constrained_layout=True)
    labels = []
    for i, r in enumerate(rows):
        ev, rc = med(r["frame_stages_ms"]["evaluate_ms"]), med(r["frame_stages_ms"]["raycast_ms"])
        ax.bar(i, ev, color="tab:orange", label="evaluation" if i == 0 else None)
        ax.bar(i, rc, bottom=ev, color="tab:blue", label="ray casting" if i == 0 else None)
        ax.text(i, med(r["frame_ms"]) + 3, f"{med(r['frame_ms']):.0f} ms", ha="center", fontsize=8)
        labels.append(f"{Path(r['store']).stem.replace('store-dark-current-', '')}\n{r['variant']}")
    ax.axhline(50, color="grey", ls="--", lw=0.8)
    ax.text(-0.45, 52, "target 50 ms", ha="left", fontsize=7, color="grey")
    ax.set_ylim(0, max(med(r["frame_ms"]) for r in rows) * 1.15)
    ax.set_xticks(range(len(rows)), labels, fontsize=8)
    ax.set_ylabel("ms per 512x512 frame (median)")
    ax.set_title(f"Frame stages, dark-current stores: before ({doc.get('before')}) and after")
    ax.legend(fontsize=8)
    fig.savefig(IMG / "perf_frame.png", dpi=110)
    plt.close(fig)


def peers_runs() -> list[tuple[str, dict[str, float]]]:
    """Each ``peers*.json`` run at 10^7 segments with tckmap in it, oldest first: its name
    and every avrcl variant's median wall time over tckmap's in the same run."""
    runs = []
    for f in SOURCE.glob("peers*.json"):
        d = json.loads(f.read_text())
        for r in d.get("results", []):
            tck = r.get("tckmap -tod")
            if r.get("segments") != 10_000_000 or not isinstance(tck, dict) or "wall_s" not in tck:
                continue
            ratios = {k: med(v["wall_s"]) / med(tck["wall_s"]) for k, v in r.items()
                      if k.startswith("avrcl") and isinstance(v, dict) and "wall_s" in v}
            runs.append((d.get("written_unix", 0.0), f.stem, ratios))
    return [(name, ratios) for _, name, ratios in sorted(runs)]


def plot_peers(runs: list[tuple[str, dict[str, float]]]) -> None:
    """avrcl's wall time over ``tckmap -tod``'s on the 10^7-segment ``.tck``, one group of
    bars a run (``bench_peers.py``; each ratio within one run, the programs alternating),
    the target 0.5 drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = [("avrcl headlight", "tab:blue"), ("avrcl sun (sampled)", "tab:orange")]
    fig, ax = plt.subplots(figsize=(7.5, 3.6), constrained_layout=True)
    width = 0.38
    for i, (_, ratios) in enumerate(runs):
        for j, (key, colour) in enumerate(series):
            if key in ratios:
                x = i + (j - 0.5) * width
                ax.bar(x, ratios[key], width, color=colour, label=key if i == 0 else None)
                ax.text(x, ratios[key] + 0.03, f"{ratios[key]:.2f}", ha="center", fontsize=7)
    ax.axhline(1.0, color="black", lw=0.8)
    ax.axhline(0.5, color="grey", ls="--", lw=0.8)
    ax.text(-0.5, 0.53, "target 0.5", ha="left", fontsize=7, color="grey")
    # peers.json is the first round's run (the table)
    ax.set_xticks(range(len(runs)), [name.replace("peers_", "") if name != "peers" else "round1"
                                     for name, _ in runs], fontsize=8)
    ax.set_ylabel("wall time / tckmap -tod's (same run)")
    ax.set_title("10^7-segment .tck, 256 voxels: avrcl against MRtrix3 tckmap -tod, run by run")
    ax.legend(fontsize=8)
    fig.savefig(IMG / "perf_peers.png", dpi=110)
    plt.close(fig)


def main() -> None:
    global IMG, SOURCE
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results-dir", type=Path, default=C.RESULTS, help="where the JSON files are read")
    a = C.parse_args(ap, {})
    SOURCE = a.results_dir
    if C.OUT != C.RESULTS:
        IMG = C.OUT
    j = jobs()
    if j:
        plot_scaling(j)
    r = renders()
    if r:
        plot_render(r)
    frame = load("render_frame_round8") or load("render_frame_round7") or load("render_frame_round4")  # the newest
    if frame:
        plot_frame(frame)
    peers = peers_runs()
    if peers:
        plot_peers(peers)
    text = summary()
    C.OUT.mkdir(parents=True, exist_ok=True)
    (C.OUT / "summary.md").write_text("# Targets\n\nGenerated by `benchmarks/report.py` from results/*.json.\n\n"
                                          + text + "\n")
    print(text)


if __name__ == "__main__":
    main()
