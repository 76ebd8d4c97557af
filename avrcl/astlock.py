"""One lock for work that builds Python syntax trees while other threads may do so too.

CPython 3.11's AST constructor keeps its recursion counter per interpreter, not per
thread, so two threads parsing at once fail now and then with "SystemError: AST
constructor recursion depth mismatch". numpy's .npy header parser uses
``ast.literal_eval`` and pyopencl's mako templates compile Python; both run in worker
threads when an executor runs blocks in threads (seen in the service tests). The
lock is re-entrant, so a locked section may call another.
"""

from __future__ import annotations

import threading

AST_LOCK = threading.RLock()
