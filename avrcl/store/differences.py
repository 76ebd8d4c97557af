"""How an existing store differs from the one a job would write, in words.

:func:`store_differences` compares a store's manifest with a job's header;
:func:`rerun_message` turns the differences into the refusal a rerun gets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def store_differences(old: dict[str, Any], new: dict[str, Any],
                      inputs: tuple[dict[str, Any], ...] | None = None, *,
                      bounds: bool = True) -> list[tuple[str, str, str]]:
    """How an existing store's manifest ``old`` differs from the header ``new`` a job
    would write (and its ``inputs``): ``(what, old, new)`` in words, empty when the same.
    Inputs are compared only where both sides recorded them (stores before they were)."""
    out: list[tuple[str, str, str]] = []

    def grid_words(levels: list[dict[str, Any]]) -> tuple[str, str, str]:
        g = [lv["grid"] for lv in levels]
        res = ", ".join(str(max(x["shape"])) for x in g)
        return (f"resolution {res}", f"block size {g[0]['block_size']}",
                f"bounds {g[0]['bounds']}" if bounds else "")

    for a, b in zip(grid_words(old["levels"]), grid_words(new["levels"]), strict=True):
        if a != b:
            out.append((a.rsplit(" ", 1)[0], a, b))
    if old.get("sh", {}).get("order") != new["sh"]["order"]:
        out.append(("order", f"order {old.get('sh', {}).get('order')}", f"order {new['sh']['order']}"))
    for key in ("types", "channels", "precision"):
        if old.get(key) != new[key]:
            out.append((key, f"{key} {old.get(key)}", f"{key} {new[key]}"))
    so, sn = old.get("scene") or {}, new["scene"]
    for key in sorted(set(so) | set(sn)):
        if so.get(key) == sn.get(key):
            continue
        if isinstance(sn.get(key), dict):  # sh settings: name the fields
            for k in sorted(set(so.get(key) or {}) | set(sn[key])):
                va, vb = (so.get(key) or {}).get(k), sn[key].get(k)
                if va != vb and not (key == "sh" and k == "order"):
                    out.append((f"{key}.{k}", f"{key}.{k} {va}", f"{key}.{k} {vb}"))
        elif key in ("lights", "materials"):
            out.append((key, f"{key} {_brief(so.get(key))}", f"{key} {_brief(sn.get(key))}"))
        elif key != "line_types":  # named as "types" above
            out.append((key, f"{key} {so.get(key)}", f"{key} {sn.get(key)}"))
    if inputs and old.get("inputs"):
        if [dict(d) for d in old["inputs"]] != [dict(d) for d in inputs]:
            same = [(d.get("bytes"), d.get("radius")) for d in old["inputs"]] == \
                [(d.get("bytes"), d.get("radius")) for d in inputs]
            out.append(("inputs", inputs_words(old["inputs"]),
                        "inputs of the same sizes with other contents" if same else inputs_words(list(inputs))))
    if not out and bounds:  # anything the words above miss still counts
        keys = sorted(k for k in new if old.get(k) != new[k])
        if keys:
            out.append(("description", f"another {', '.join(keys)}", f"its own {', '.join(keys)}"))
    return out


def _brief(items: Any) -> str:
    """Lights or materials in a few words: each one's fields, numbers short."""
    import json

    def short(v: Any) -> Any:
        if isinstance(v, float):
            return float(f"{v:.3g}")
        if isinstance(v, list | tuple):
            return [short(x) for x in v]
        return v

    text = " | ".join(" ".join(f"{k} {json.dumps(short(v))}" for k, v in d.items()) if isinstance(d, dict)
                     else str(d) for d in items or [])
    return f"[{text[:200]}{'...' if len(text) > 200 else ''}]"


def rerun_message(path: Path, diff: list[tuple[str, str, str]]) -> str:
    """'s.avr was made with resolution 64, order 6; this job asks resolution 128, order 2; ...'"""
    return (f"{path} was made with {', '.join(d[1] for d in diff)}; this job asks "
            f"{', '.join(d[2] for d in diff)}; use --force to replace it (or choose another output)")


def inputs_words(inputs: list[dict[str, Any]]) -> str:
    """A store's or job's inputs in words: path (where known), bytes, radius."""

    def one(d: dict[str, Any]) -> str:
        r = f", radius {d['radius']}" if d.get("radius") is not None else ""
        return f"{d['path']} ({d.get('bytes')} bytes{r})" if d.get("path") else f"{d.get('bytes')} bytes{r}"

    return "inputs: " + ", ".join(one(d) for d in inputs)
