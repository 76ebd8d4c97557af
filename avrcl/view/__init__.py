"""The interactive viewer in the browser (``avrcl view``, and ``avrcl serve``'s ``/jobs/{id}/view/``).

:mod:`.encoding` turns a store's level and region into the dense coefficient textures the
page's WebGL2 shaders sample (and picks the level that fits the browser's budget);
:mod:`.state` reads the page's view (camera and render-time controls) into the
renderer's camera and options and writes the matching ``avrcl render`` command line;
:mod:`.app` serves the page, the manifest, the coefficients and the fallback frames
(the server's OpenCL renderer) under the service's security rules. The page itself is
plain JavaScript and WebGL2 in ``static/`` (no build step, nothing from a CDN);
``docs/viewer.md`` says how its shaders follow ``kernels/evaluate.cl`` and
``kernels/raycast.cl``.
"""

from __future__ import annotations
