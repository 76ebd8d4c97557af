"""What every stage shares and none owns: segments, the grid and its blocks, the scene,
spherical harmonics and sphere samplings, the camera, errors, host memory, progress.

Nothing here imports a stage (``partition``, ``voxelize``, ``store``, ``render``,
``jobs``) or OpenCL.
"""
