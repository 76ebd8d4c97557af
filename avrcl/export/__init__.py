"""A coefficient store as image files other tools open: NIfTI for MRtrix3 and FSLeyes, VTK for ParaView.

* :mod:`.volumes`: a level's region as dense arrays, density, opacity and colour at a view and
  the area channel's SH (:func:`export_volumes`, :class:`Volumes`);
* :mod:`.mrtrix_sh`: avrcl's SH coefficients in MRtrix3's SH image layout, and the area
  kernel's deconvolution to line orientations (``tod``);
* :mod:`.nifti`, :mod:`.vti`: the two file formats;
* :mod:`.writer`: the whole step and the rules for outputs (:func:`export_store`).

Conventions and the comparison with ``tckmap -tod``: ``docs/export.md``.
"""

from __future__ import annotations

from .mrtrix_sh import area_to_tod, from_mrtrix, mrtrix_n_volumes, to_mrtrix
from .volumes import QUANTITIES, SH_KINDS, Volumes, export_volumes
from .writer import export_store, output_format, output_paths

__all__ = ["QUANTITIES", "SH_KINDS", "Volumes", "area_to_tod", "export_store", "export_volumes", "from_mrtrix",
           "mrtrix_n_volumes", "output_format", "output_paths", "to_mrtrix"]
