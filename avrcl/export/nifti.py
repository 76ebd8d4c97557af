"""NIfTI-1 (``.nii.gz``, ``.nii``) files of exported volumes, through nibabel.

One file per quantity (a NIfTI image holds one array): ``density`` and ``opacity`` 3-D,
``color`` 4-D with 3 volumes (linear RGB), ``sh`` 4-D with MRtrix3's SH volumes (an image
``mrview``'s ODF tool and ``sh2amp`` read as it is). float32. The affine (sform and qform,
code 1, scanner) maps voxel indices to the centres of avrcl's voxels in the world frame
(:meth:`avrcl.export.volumes.Volumes.affine`), which is the frame of a ``.tck`` tractogram
(RAS, mm), so the images overlay the tractogram in ``mrview`` and FSLeyes. The header's
``descrip`` begins with :data:`MARK`: what lets ``--force`` replace a file this command wrote,
and only such a file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import AvrclError
from ..io.durable import replacing
from .volumes import Volumes

#: The start of the ``descrip`` field of every NIfTI file ``avrcl export`` writes.
MARK = "avrcl export"
SUFFIXES = (".nii.gz", ".nii")


def nifti_suffix(path: str | Path) -> str | None:
    """The NIfTI suffix ``path`` ends with (case-insensitive), or None."""
    name = str(path).lower()
    return next((s for s in SUFFIXES if name.endswith(s)), None)


def nifti_image(volumes: Volumes, quantity: str):  # -> nibabel.Nifti1Image
    """The NIfTI image of one quantity of ``volumes``."""
    import nibabel as nib

    data = np.asarray(volumes.arrays[quantity], dtype=np.float32)
    img = nib.Nifti1Image(data, volumes.affine())
    img.set_sform(volumes.affine(), code=1)
    img.set_qform(volumes.affine(), code=1)
    img.header.set_xyzt_units("mm")
    extra = f" {volumes.info['sh']['kind']} lmax={volumes.info['sh']['lmax']}" if quantity == "sh" else ""
    img.header["descrip"] = f"{MARK} {quantity}{extra} L{volumes.level}".encode()[:80]
    return img


def write_nifti(volumes: Volumes, quantity: str, path: str | Path) -> Path:
    """Write one quantity to ``path`` (``.nii.gz`` or ``.nii``), atomically (a temporary
    beside it, renamed into place)."""
    import nibabel as nib

    path = Path(path)
    suffix = nifti_suffix(path)
    if suffix is None:
        raise AvrclError(f"{path}: a NIfTI file ends with .nii.gz or .nii")
    img = nifti_image(volumes, quantity)
    with replacing(path, suffix=suffix) as tmp:
        nib.save(img, str(tmp))
    return path


def written_by_export(path: str | Path) -> bool:
    """Whether ``path`` is a NIfTI file whose header says ``avrcl export`` wrote it."""
    import nibabel as nib

    try:
        hdr = nib.load(str(path)).header
        return bytes(hdr["descrip"]).decode("ascii", "replace").startswith(MARK)
    except Exception:  # noqa: BLE001 (anything unreadable is not ours)
        return False
