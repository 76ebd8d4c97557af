"""``avrcl export``'s whole step: a store to NIfTI or VTK image files, and the rules for outputs.

:func:`export_store` opens the store, evaluates the asked quantities
(:func:`~avrcl.export.volumes.export_volumes`) and writes them by the output's suffix:

* ``.nii.gz`` / ``.nii``: one NIfTI file per quantity (:mod:`.nifti`). One quantity goes to
  the named file; several go to the name with ``_QUANTITY`` before the suffix
  (``out.nii.gz`` -> ``out_density.nii.gz``, ``out_sh.nii.gz``, ...);
* ``.vti``: one file with every quantity as a cell array (:mod:`.vti`).

Existing outputs: refused, unless ``force``; even then only a file that ``avrcl export``
wrote (its mark: the NIfTI ``descrip``, the ``.vti`` field data) is replaced, never anything
else (a folder, a link, another program's file). Every check is made before anything is
written or evaluated.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..core.errors import AvrclError, StoreError
from . import nifti, vti
from .volumes import QUANTITIES, Volumes, export_volumes

FORMATS = {"nifti": ".nii.gz, .nii", "vti": ".vti"}


def output_format(path: str | Path) -> str:
    """"nifti" or "vti" by ``path``'s suffix; :class:`~avrcl.core.errors.AvrclError` otherwise."""
    if nifti.nifti_suffix(path):
        return "nifti"
    if str(path).lower().endswith(".vti"):
        return "vti"
    raise AvrclError(f"{path}: unknown output type; the name must end with .nii.gz or .nii (NIfTI) or .vti "
                     f"(VTK image data)")


def output_paths(path: str | Path, what: Sequence[str]) -> dict[str, Path]:
    """The file each quantity goes to (the module doc); for ``.vti`` every quantity's is ``path``."""
    path = Path(path)
    if output_format(path) == "vti" or len(what) == 1:
        return {w: path for w in what}
    suffix = nifti.nifti_suffix(path) or ""
    stem = path.name[: len(path.name) - len(suffix)]
    return {w: path.with_name(f"{stem}_{w}{suffix}") for w in what}


def check_outputs(paths: Sequence[Path], force: bool) -> None:
    """Refuse outputs that exist (unless ``force``), and, with ``force``, any that ``avrcl
    export`` did not write; a missing parent folder is refused too (nothing is created
    outside the named place)."""
    for p in dict.fromkeys(paths):
        if not p.parent.is_dir():
            raise AvrclError(f"{p}: the folder {p.parent} does not exist")
        if not os.path.lexists(p):
            continue
        if not force:
            raise AvrclError(f"{p}: already exists; pass --force to replace it (only a file avrcl export wrote)")
        ours = p.is_file() and not p.is_symlink() and (
            nifti.written_by_export(p) if output_format(p) == "nifti" else vti.written_by_export(p))
        if not ours:
            raise AvrclError(f"{p}: exists and was not written by avrcl export; refusing to replace it "
                             f"(remove it yourself or choose another name)")


def write_volumes(volumes: Volumes, output: str | Path, force: bool = False) -> list[Path]:
    """Write ``volumes`` to ``output`` by its suffix; the files written."""
    paths = output_paths(output, list(volumes.arrays))
    check_outputs(list(paths.values()), force)
    if output_format(output) == "vti":
        return [vti.write_vti(volumes, output)]
    return [nifti.write_nifti(volumes, w, p) for w, p in paths.items()]


def export_store(store: Any, output: str | Path, what: Sequence[str] = QUANTITIES, *, force: bool = False,
                 **options: Any) -> tuple[Volumes, list[Path]]:
    """Export ``store`` (a path or an opened store) to ``output``: the volumes and the files
    written. ``options``: the keywords of :func:`~avrcl.export.volumes.export_volumes`."""
    from ..store import Store, open_store

    what = tuple(dict.fromkeys(what))
    fmt = output_format(output)
    if fmt == "vti":
        vti.vtk_modules()  # fail before the work when VTK is missing
    check_outputs(list(output_paths(output, what).values()), force)
    if not isinstance(store, Store):
        if not Path(store, "manifest.json").is_file():
            raise StoreError(f"{store}: not a coefficient store (no manifest.json there)")
        store = open_store(store)
    volumes = export_volumes(store, what, **options)
    say = options.get("progress") or (lambda text: None)
    say(f"writing {output}")
    return volumes, write_volumes(volumes, output, force=force)
