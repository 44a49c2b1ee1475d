"""`bonedrill`: run the server (default) or print the demo phantom's key parameters."""

from __future__ import annotations

import argparse
import logging
import os
import sys


def _summary() -> int:
    from services.force import simulate
    from services.path import CloudIndex
    from services.phantom import make_phantom
    from services.prediction import with_predictions
    from services.scan import volume_to_cloud

    ph = make_phantom()
    index = CloudIndex(volume_to_cloud(ph.volume))
    path = ph.default_path()
    r = with_predictions(simulate(index, path))
    print(f"demo phantom: {index.n_points} points, path {path.length_mm:.2f} mm")
    for name, v in r.boundaries.as_dict().items():
        print(f"  {name:8s} {v:8.3f} mm" if v is not None else f"  {name:8s}     none")
    for name in ("f_peak1", "f_s", "f_peak2"):
        print(f"  {name:8s} {getattr(r.key, name):8.3f} N")
    for name in ("h_p1", "h_s", "h_p2"):
        print(f"  {name:8s} {getattr(r.key, name):8.3f} mm")
    for name, v in (r.predicted_switch_mm or {}).items():
        print(f"  {name:8s} {v:8.3f} mm (predicted switch)" if v is not None else f"  {name} none")
    return 0


def main(argv: list[str] | None = None) -> int:
    from app.serving import ServerLimits, raise_fd_limit, uvicorn_options

    parser = argparse.ArgumentParser(prog="bonedrill", description=__doc__)
    sub = parser.add_subparsers(dest="cmd")
    serve = sub.add_parser(
        "serve",
        help="start the server (the default)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    serve.add_argument(
        "--host", default=argparse.SUPPRESS, help="default: BONEDRILL_HOST, else 127.0.0.1"
    )
    serve.add_argument(
        "--port", type=int, default=argparse.SUPPRESS, help="default: BONEDRILL_PORT, else 8000"
    )
    lim = ServerLimits()
    serve.add_argument(
        "--header-timeout",
        type=float,
        default=lim.header_timeout_s,
        help="s a request's line and headers may take (slowloris)",
    )
    serve.add_argument(
        "--max-pending",
        type=int,
        default=lim.max_pending,
        help="connections still sending headers; past it the oldest is closed",
    )
    serve.add_argument(
        "--limit-concurrency",
        type=int,
        default=lim.limit_concurrency,
        help="connections + tasks; past it HTTP requests get 503",
    )
    serve.add_argument(
        "--timeout-keep-alive", type=int, default=lim.timeout_keep_alive_s, help="idle s"
    )
    sub.add_parser("summary", help="print the demo phantom's key parameters and exit")
    args = parser.parse_args(argv)
    if args.cmd == "summary":
        return _summary()

    import uvicorn

    from app.config import Settings
    from app.main import create_app

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    settings = Settings()
    host = getattr(args, "host", None) or settings.host
    port = getattr(args, "port", None) or settings.port
    defaults = ServerLimits()
    limits = ServerLimits(
        header_timeout_s=getattr(args, "header_timeout", defaults.header_timeout_s),
        max_pending=getattr(args, "max_pending", defaults.max_pending),
        limit_concurrency=getattr(args, "limit_concurrency", defaults.limit_concurrency),
        timeout_keep_alive_s=getattr(args, "timeout_keep_alive", defaults.timeout_keep_alive_s),
    )
    raise_fd_limit()
    app = create_app(settings)
    base = f"http://{host}:{port}"
    print(f"bonedrill {base}/  (API docs {base}/docs)", flush=True)
    if settings.viser_port:
        print(f"3D viewer {base}/viewer/  (viser on 127.0.0.1:{settings.viser_port})", flush=True)
    if app.state.token_generated:
        print(f"access token (set BONEDRILL_TOKEN to choose one): {app.state.token}", flush=True)
    print(f"data directory: {os.path.abspath(settings.data_dir)}  (Ctrl-C stops)", flush=True)
    uvicorn.run(app, host=host, port=port, log_level="info", **uvicorn_options(limits))
    return 0


if __name__ == "__main__":
    sys.exit(main())
