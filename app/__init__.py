"""bonedrill's adapters to the world: FastAPI routes, websocket, persistence, the viser viewer."""

__version__ = "0.1.0"
