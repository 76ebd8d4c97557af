"""Files in and out: line-data readers by format, images, checksums, durable writes.

``readers`` dispatches an :class:`~avrcl.io.inputs.InputSpec` to the reader of its
format (``npy``, ``polylines``, ``tractogram``, ``vtk``); ``validate`` checks records;
``imageio`` writes and reads PNG and OpenEXR; ``checksums`` tags digests;
``durable`` is the one atomic, fsynced file writer.
"""
