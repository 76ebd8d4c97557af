"""VTK XML image data (``.vti``) of exported volumes, for ParaView, through VTK.

One file holds every quantity as a **cell** array of a ``vtkImageData`` whose points are the
voxels' corners: origin the region's low corner, spacing ``h``, ``nx+1, ny+1, nz+1`` points,
so cell (i, j, k) is avrcl's voxel (i, j, k), world box ``origin + [ijk, ijk+1) h``. avrcl's
values are per voxel (the voxel's lines, not a sample at a point), and as cell data ParaView
draws each value over its voxel's box, in the right place; as point data on the voxel
centres it would be drawn half a voxel off (or interpolated across voxels). Arrays:
``density``, ``opacity`` (1 component), ``color`` (3, linear RGB), ``sh`` (MRtrix3's SH
layout, N components), float32. The field data ``avrcl_export`` holds the export's record as
JSON (view, types, SH layout): what lets ``--force`` replace a file this command wrote.
VTK is the optional ``vtk`` extra (``pip install 'avrcl[vtk]'``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import AvrclError
from ..io.durable import replacing
from .volumes import Volumes

#: The field data array that marks a ``.vti`` file of ``avrcl export``.
MARK = "avrcl_export"


def vtk_modules() -> Any:
    try:
        from vtkmodules.util import numpy_support
        from vtkmodules.vtkCommonCore import vtkStringArray
        from vtkmodules.vtkCommonDataModel import vtkImageData
        from vtkmodules.vtkIOXML import vtkXMLImageDataReader, vtkXMLImageDataWriter
    except ImportError as exc:
        raise AvrclError(f"writing .vti needs VTK (pip install 'avrcl[vtk]'): {exc}") from None
    return numpy_support, vtkStringArray, vtkImageData, vtkXMLImageDataWriter, vtkXMLImageDataReader


def image_data(volumes: Volumes) -> Any:
    """The ``vtkImageData`` of ``volumes``: every array as cell data (module doc)."""
    numpy_support, vtkStringArray, vtkImageData, _, _ = vtk_modules()
    img = vtkImageData()
    nx, ny, nz = (int(x) for x in volumes.dims)
    img.SetDimensions(nx + 1, ny + 1, nz + 1)
    img.SetOrigin(*(float(x) for x in volumes.origin))
    img.SetSpacing(volumes.h, volumes.h, volumes.h)
    for name, arr in volumes.arrays.items():
        a = np.asarray(arr, dtype=np.float32)
        k = 1 if a.ndim == 3 else a.shape[3]
        # VTK's cell order is x fastest: Fortran order of the [i, j, k] array.
        flat = np.ascontiguousarray(a.reshape(nx * ny * nz, k, order="F") if k > 1 else a.ravel(order="F"))
        va = numpy_support.numpy_to_vtk(flat, deep=True)
        va.SetName(name)
        img.GetCellData().AddArray(va)
    if "density" in volumes.arrays:
        img.GetCellData().SetActiveScalars("density")
    mark = vtkStringArray()
    mark.SetName(MARK)
    mark.InsertNextValue(json.dumps(volumes.info, sort_keys=True))
    img.GetFieldData().AddArray(mark)
    return img


def write_vti(volumes: Volumes, path: str | Path) -> Path:
    """Write ``volumes`` to ``path`` (``.vti``: appended binary, zlib), atomically."""
    _, _, _, vtkXMLImageDataWriter, _ = vtk_modules()
    path = Path(path)
    if not str(path).lower().endswith(".vti"):
        raise AvrclError(f"{path}: a VTK image data file ends with .vti")
    writer = vtkXMLImageDataWriter()
    writer.SetInputData(image_data(volumes))
    writer.SetCompressorTypeToZLib()
    with replacing(path, suffix=".vti") as tmp:
        writer.SetFileName(str(tmp))
        if writer.Write() != 1:
            raise AvrclError(f"{path}: VTK could not write the image data")
    return path


def read_vti(path: str | Path) -> tuple[Any, dict[str, Any] | None]:
    """The ``vtkImageData`` of a ``.vti`` file and its export record (None if it has none).
    Raises :class:`~avrcl.core.errors.AvrclError` when VTK cannot read it."""
    _, _, _, _, vtkXMLImageDataReader = vtk_modules()
    from vtkmodules.vtkCommonCore import vtkOutputWindow, vtkStringOutputWindow

    errors: list[str] = []
    vtkOutputWindow.SetInstance(vtkStringOutputWindow())  # VTK's messages out of the terminal (as io/vtk.py)
    reader = vtkXMLImageDataReader()
    reader.AddObserver("ErrorEvent", lambda obj, event: errors.append(event))
    if not reader.CanReadFile(str(path)):
        raise AvrclError(f"{path}: not a VTK XML image data file")
    reader.SetFileName(str(path))
    reader.Update()
    img = reader.GetOutput()
    if errors or img is None:
        raise AvrclError(f"{path}: VTK could not read it")
    mark = img.GetFieldData().GetAbstractArray(MARK)
    record = json.loads(mark.GetValue(0)) if mark is not None and mark.GetNumberOfValues() else None
    return img, record


def written_by_export(path: str | Path) -> bool:
    """Whether ``path`` is a ``.vti`` file that ``avrcl export`` wrote (it has the mark)."""
    try:
        return read_vti(path)[1] is not None
    except AvrclError:
        return False
