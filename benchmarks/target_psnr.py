"""Predicted against measured PSNR of ``avrcl preprocess --target-psnr`` (docs/accuracy.md, section 6).

For each scene and target: ``avrcl preprocess INPUT --scene S --target-psnr T --json``
(the pilot's choice and prediction), then ``avrcl render STORE -o AVR.exr``, ``avrcl
reference INPUT --scene S --resolution R --like AVR.exr -o REF.exr`` and ``avrcl compare
REF.exr AVR.exr --json``: the measured full-resolution PSNR of the same image the target
was for. Writes ``results/target_psnr.json`` and ``.md``.

    python benchmarks/target_psnr.py                 # 100k spirals and dark-current, 3 targets each
    python benchmarks/target_psnr.py --smoke         # 3k spirals, one target, a fixed resolution
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C  # noqa: E402

SMOKE = {"segments": 3000, "targets": "spirals:20", "tiles": 8,
         "preprocess_args": "--resolution 64 --order 4 --tolerance 0.01 --block-size 32"}


def one(scene: str, n: int, target: float, work: Path, tiles: int, extra: list[str]) -> dict[str, Any]:
    """Preprocess with the target, render, reference, compare: one row."""
    data = C.dataset(scene, n)
    store = work / f"{scene}-{target:g}.avr"
    shutil.rmtree(store, ignore_errors=True)
    pre = C.run_measured(C.avrcl_cmd("preprocess", str(data), "--scene", scene, "-o", str(store),
                                     "--target-psnr", str(target), "--pilot-tiles", str(tiles), "--json", *extra))
    summary = json.loads(pre["stdout"])
    tgt = summary["target"]
    chosen = tgt["chosen"]
    avr, ref = work / f"{scene}-{target:g}.exr", work / f"{scene}-{target:g}-ref.exr"
    C.run_measured(C.avrcl_cmd("render", str(store), "-o", str(avr)))
    C.run_measured(C.avrcl_cmd("reference", str(data), "--scene", scene, "--resolution",
                               str(chosen["settings"]["resolution"]), "--like", str(avr), "-o", str(ref)))
    cmp = json.loads(C.run_measured(C.avrcl_cmd("compare", str(ref), str(avr), "--json"))["stdout"])
    pred = next(c for c in tgt["candidates"] if c["name"] == chosen["name"])
    shutil.rmtree(store, ignore_errors=True)
    return {"scene": scene, "segments": n, "target": target, "chosen": chosen["name"],
            "settings": chosen["settings"], "predicted_psnr": pred["predicted_psnr"], "psnr_se": pred["psnr_se"],
            "measured_psnr": cmp["full"]["psnr"], "pilot_s": tgt["seconds"],
            "candidates_run": sum(1 for c in tgt["candidates"] if "predicted_psnr" in c),
            "preprocess_s": summary["seconds_partition"] + summary["seconds_voxelize"],
            "predicted_preprocess_s": pred["predicted_preprocess_s"], "wall_s": pre["wall_s"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segments", type=int, default=100_000)
    ap.add_argument("--targets", default="spirals:26,28,29;dark-current:26,28,30",
                    help="SCENE:T1,T2;SCENE:T... (dB)")
    ap.add_argument("--tiles", type=int, default=16, help="--pilot-tiles")
    ap.add_argument("--preprocess-args", default="", help="more avrcl preprocess flags, e.g. '--resolution 64'")
    args = C.parse_args(ap, SMOKE, argv)
    work = C.SCRATCH / "target-psnr"
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    unreachable: list[dict[str, Any]] = []
    for part in args.targets.split(";"):
        scene, _, ts = part.partition(":")
        for t in ts.split(","):
            try:
                row = one(scene, args.segments, float(t), work, args.tiles, args.preprocess_args.split())
            except RuntimeError as exc:  # e.g. the target is out of reach: recorded, not fatal
                unreachable.append({"scene": scene, "target": float(t), "error": str(exc)[-600:]})
                print(f"{scene} {t}: {str(exc)[-600:]}", file=sys.stderr)
                continue
            print(json.dumps(row), file=sys.stderr)
            rows.append(row)
    md = C.md_table(["scene", "target dB", "chosen", "predicted dB", "± SE", "measured dB", "measured - predicted",
                     "pilot s", "rungs run", "preprocess s", "predicted pre s"],
                    [[r["scene"], r["target"], r["chosen"], round(r["predicted_psnr"], 2), round(r["psnr_se"], 2),
                      round(r["measured_psnr"], 2), round(r["measured_psnr"] - r["predicted_psnr"], 2),
                      round(r["pilot_s"], 1), r["candidates_run"], round(r["preprocess_s"], 1),
                      round(r["predicted_preprocess_s"], 1)] for r in rows])
    C.write_results("target_psnr", {"machine": C.machine(), "segments": args.segments, "tiles": args.tiles,
                                    "rows": rows, "unreachable": unreachable}, md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
