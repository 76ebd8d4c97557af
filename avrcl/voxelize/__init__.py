"""Voxelization of one block: clip segments to voxels (:mod:`.clip`), light them
(:mod:`.lighting` and its kernel :mod:`.light_kernel`, or the exact headlight path
:mod:`.funk_hecke` and its kernel :mod:`.fh_kernel`), project onto spherical
harmonics (:mod:`.voxelizer`), truncate, pack and write (:mod:`.block`).

The submodules are imported by name; this package itself imports nothing.
"""
