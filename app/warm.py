"""The core's compiled kernels, loaded on import (``services.force.warm_up``).

Preloaded by the compute pool's forkserver (``app.compute``): every worker forked from it
starts with the kernels in memory, instead of each loading them again from numba's on-disk
cache (~0.4 s of CPU a worker, at every start of the server and for every replacement).
"""

from __future__ import annotations

from services import force

force.warm_up()
