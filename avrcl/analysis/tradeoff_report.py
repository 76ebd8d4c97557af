"""The trade study's outputs: ``tradeoff.csv``, ``tradeoff.md``, ``tradeoff.json``, the
plot ``tradeoff.png`` (fronts drawn, recommended point starred) and side-by-side images."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .tradeoff_result import Row, StudyResult, json_default

# ------------------------------------------------------------------------------ outputs

CSV_COLUMNS = [f for f in Row.__dataclass_fields__]


def write_csv(path: Path, rows: list[Row]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS + ["cost_s"])
        for r in rows:
            w.writerow([getattr(r, k) for k in CSV_COLUMNS] + [r.cost_s])


def markdown_table(rows: list[Row], case: str) -> str:
    """A Markdown table of one case's rows; front points marked T (time) and B (bytes), recommended **bold**."""
    head = ("| setting | method | pre s | render ms | store MB | coef/vox | RMSE | PSNR dB | SSIM "
            "| RMSE blur | PSNR blur | SSIM blur | front |\n"
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    lines = [head]
    for r in (r for r in rows if r.case == case):
        name = f"**{r.name}**" if r.recommended else r.name
        front = ("T" if r.front_time else "") + ("B" if r.front_bytes else "")
        lines.append(f"| {name} | {r.method} | {r.preprocess_s:.1f} | {r.render_ms:.0f} | {r.store_bytes / 1e6:.1f} "
                     f"| {r.coeffs_per_voxel:.1f} | {r.rmse:.5f} | {r.psnr:.2f} | {r.ssim:.4f} | {r.rmse_blur:.5f} "
                     f"| {r.psnr_blur:.2f} | {r.ssim_blur:.4f} | {front} |")
    return "\n".join(lines)


def plot(path: Path, rows: list[Row], error: str = "rmse_blur") -> None:
    """Error against time and against store bytes, one row of panels per case; fronts drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = sorted({r.case for r in rows})
    fig, axes = plt.subplots(len(cases), 2, figsize=(13, 5.2 * len(cases)), squeeze=False)
    knobs = sorted({r.knob for r in rows})
    colours = {k: plt.get_cmap("tab20")(i % 20) for i, k in enumerate(knobs)}
    for row_axes, case in zip(axes, cases, strict=True):
        mine = [r for r in rows if r.case == case]
        for ax, (xname, xlabel, front_attr) in zip(row_axes, (
                ("cost_s", "preprocess + render time (s)", "front_time"),
                ("store_bytes", "store size (MB)", "front_bytes")), strict=True):
            scale = 1e-6 if xname == "store_bytes" else 1.0
            for r in mine:
                x, y = getattr(r, xname) * scale, r.error(error)
                ax.scatter([x], [y], color=colours[r.knob], s=60 if getattr(r, front_attr) else 25,
                           edgecolors="k" if getattr(r, front_attr) else "none", zorder=3,
                           label=r.knob)
                ax.annotate(r.name, (x, y), textcoords="offset points", xytext=(4, 3), fontsize=6.5)
                if r.recommended:
                    ax.scatter([x], [y], marker="*", s=320, facecolors="none", edgecolors="crimson",
                               linewidths=1.6, zorder=4)
            front = sorted((getattr(r, xname) * scale, r.error(error)) for r in mine if getattr(r, front_attr))
            if front:
                fx, fy = zip(*front, strict=True)
                ax.step(fx, fy, where="post", color="crimson", lw=1.2, alpha=0.7, zorder=2, label="Pareto front")
            ax.set_xscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(f"{error} vs reference")
            ax.set_title(f"{case}: {error} against {xlabel.split(' (')[0]}")
            ax.grid(True, which="both", alpha=0.3)
            handles, labels = ax.get_legend_handles_labels()
            uniq = dict(zip(labels, handles, strict=True))
            ax.legend(uniq.values(), uniq.keys(), fontsize=7, loc="upper right")
    fig.suptitle("avrcl trade study (star: recommended; ringed: on the front)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def side_by_side(path: Path, panels: Sequence[tuple[str, np.ndarray]], background: Sequence[float] = (0, 0, 0),
                 ) -> None:
    """A row of images (premultiplied RGBA float, or uint8 RGBA already display-ready) with titles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.imageio import srgb_encode
    from .compare import composite

    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.5), squeeze=False)
    for ax, (title, px) in zip(axes[0], panels, strict=True):
        if px.dtype == np.uint8:
            shown = px
        else:
            shown = srgb_encode(np.clip(composite(px, tuple(background)), 0, 1))  # type: ignore[arg-type]
        ax.imshow(shown, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_side_by_side(path: Path, case: str, rows: list[Row], reference: np.ndarray,
                       pixels: dict[tuple[str, str], np.ndarray], supersample: int) -> bool:
    """Reference | defaults | recommended | difference (recommended - reference) of one case."""
    from .compare import difference_image

    by = {r.name: r for r in rows if r.case == case}
    rec = next((r for r in by.values() if r.recommended), None)
    panels: list[tuple[str, np.ndarray]] = [(f"reference, {supersample}x{supersample} supersampled tubes", reference)]
    if "default" in by and (case, "default") in pixels:
        d = by["default"]
        panels.append((f"AVR defaults: PSNR {d.psnr:.2f} dB, SSIM {d.ssim:.3f}", pixels[(case, "default")]))
    if rec is not None and rec.name != "default" and (case, rec.name) in pixels:
        panels.append((f"AVR {rec.name}: PSNR {rec.psnr:.2f} dB, SSIM {rec.ssim:.3f}", pixels[(case, rec.name)]))
    chosen = rec if rec is not None else by.get("default")
    if chosen is None or (case, chosen.name) not in pixels:
        return False
    diff, scale = difference_image(reference, pixels[(case, chosen.name)])
    panels.append((f"{chosen.name} - reference (luminance, +-{scale:.3f})", diff))
    side_by_side(path, panels)
    return True


def write_outputs(out: Path, result: StudyResult) -> dict[str, str]:
    """CSV, Markdown, JSON and the plot of a study; returns their paths."""
    paths = {"csv": out / "tradeoff.csv", "markdown": out / "tradeoff.md", "json": out / "tradeoff.json",
             "plot": out / "tradeoff.png"}
    write_csv(paths["csv"], result.rows)
    md = [f"# Trade study ({result.seconds:.0f} s, error = {result.error}, recommended: {result.recommended})", ""]
    for case in sorted({r.case for r in result.rows}):
        md += [f"## {case}", "", markdown_table(result.rows, case), ""]
    paths["markdown"].write_text("\n".join(md))
    result.outputs = {k: str(v) for k, v in paths.items()}
    paths["json"].write_text(json.dumps(result.to_dict(), indent=1, default=json_default, allow_nan=True))
    if result.rows:
        plot(paths["plot"], result.rows, result.error)
    return {k: str(v) for k, v in paths.items()}
