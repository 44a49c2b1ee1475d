"""The process :class:`tests.app.uvicorn_server.LiveServer` starts:
``python -m tests.app.uvicorn_child`` with the arguments of ``tests.app.uvicorn_server``.

It starts the compute pool's forkserver (``app.compute``'s, with its environment and preloads)
before it imports the app, so that the forkserver's import of the core (~3 s) runs beside this
process's import of the app, not after it: the lifespan's ``pool.start`` then finds it running
(``forkserver.ensure_running`` is a no-op), and a server answers ~3 s sooner after its start.
The session's phantom builds (``tests/phantom_cache.py``) are installed from the environment.
"""

from __future__ import annotations


def main() -> None:
    from app import compute

    compute._context()  # the pool's own forkserver, started early

    from tests import phantom_cache
    from tests.app.uvicorn_server import _serve

    phantom_cache.install_from_env()
    _serve()


if __name__ == "__main__":
    main()
