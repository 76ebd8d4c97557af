"""``avrcl info STORE``: what a coefficient store holds, and how big it is against its input.

The figures are those of the paper's Figure 8 (storage of AVR voxels against the raw
segments): per level and line type the blocks, non-empty voxels, kept coefficients
per voxel and bytes, and the whole store's bytes over the input segments' bytes.
"""

from __future__ import annotations

from typing import Any


def info_summary(path: str, verify: bool = False) -> dict[str, Any]:
    """The dict that ``avrcl info --json`` prints: ``Store.summary()``, the input's
    ``segments`` (and ``segments_per_type``; None where unknown), ``check`` with verify."""
    from ..core.segments import SEGMENT_DTYPE
    from . import open_store

    store = open_store(path)
    out = store.summary()
    # The writer records the input as raw_segment_bytes = segments x 32 bytes (the
    # native record; avrcl.jobs.pipeline.prepare_store): the count is that, no new field.
    raw = out.get("raw_segment_bytes")
    out["segments"] = int(raw) // SEGMENT_DTYPE.itemsize if raw else None
    per_type = out.get("raw_segment_bytes_per_type")
    out["segments_per_type"] = [int(b) // SEGMENT_DTYPE.itemsize for b in per_type] if per_type else None
    if verify:
        chk = store.check("sha256")
        out["check"] = {
            "ok": len(chk.ok),
            "missing": [r.path for r in chk.missing],
            "corrupt": [{"path": r.path, "reason": why} for r, why in chk.corrupt],
        }
    return out


def _mb(n: float) -> str:
    return f"{n / 1e6:.3f} MB"


def format_summary(s: dict[str, Any]) -> str:
    """Human-readable text of :func:`info_summary`'s dict."""
    lines = [f"store {s['path']} ({s['format']} v{s['version']})"]
    for lv in s["levels"]:
        g = lv["grid"]
        lines.append(
            f"level {lv['level']}: grid {'x'.join(str(n) for n in g['shape'])} voxels of h={g['h']:.6g}, "
            f"origin ({', '.join(f'{x:.6g}' for x in g['origin'])}), "
            f"blocks of {g['block_size']}^3 ({'x'.join(str(n) for n in g['n_blocks'])})"
        )
    lines.append(f"types: {', '.join(s['types'])}")
    lines.append(
        f"channels: {', '.join(s['channels'])}; SH order {s['sh_order']} "
        f"({s['n_coeffs']} coefficients max); values {s['precision']}"
    )
    lines.append(
        f"{'level':>5} {'type':<16} {'blocks':>13} {'voxels':>12} {'coef/voxel':>10} "
        f"{'coef/vox/ch':>11} {'bytes':>14} {'vs dense':>8}"
    )
    for r in s["per_level_type"]:
        dense = f"{r['bytes'] / r['dense_bytes']:.3f}" if r["dense_bytes"] else "-"
        lines.append(
            f"{r['level']:>5} {r['type']:<16} {r['blocks']:>6}/{r['blocks_in_grid']:<6} {r['voxels']:>12} "
            f"{r['coeffs_per_voxel']:>10.2f} {r['coeffs_per_voxel_channel']:>11.2f} {r['bytes']:>14} {dense:>8}"
        )
    if s.get("missing_blocks"):
        from . import incomplete_text

        lines.append(f"incomplete: {incomplete_text(s['missing_blocks'], s['expected_blocks'])}")
    lines.append(
        f"total: {s['blocks']} blocks, {s['voxels']} voxels, {s['coeffs']} coefficients, "
        f"{_mb(s['bytes'])} ({s['block_bytes']} in blocks, {s['manifest_bytes']} manifest)"
    )
    raw = s["raw_segment_bytes"]
    if raw:
        n = s.get("segments")
        per = s.get("segments_per_type")
        count = f"{n:,} segments" if n is not None else "segments"
        if per:
            count += f" ({', '.join(f'{t} {k:,}' for t, k in zip(s['types'], per, strict=False))})"
        lines.append(
            f"input: {count}, {_mb(raw)} raw; store / raw = {s['bytes_vs_raw_segments']:.4f} "
            f"({'smaller' if s['bytes'] < raw else 'larger'} than the segments)"
        )
    else:
        lines.append("input: segments unknown (not recorded by the writer)")
    chk = s.get("check")
    if chk is not None:
        lines.append(
            f"verify: {chk['ok']} blocks ok, {len(chk['missing'])} missing, {len(chk['corrupt'])} corrupt"
        )
        lines += [f"  missing: {p}" for p in chk["missing"]]
        lines += [f"  corrupt: {c['path']}: {c['reason']}" for c in chk["corrupt"]]
    return "\n".join(lines)
