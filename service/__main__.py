"""`python -m service`: serve the API with uvicorn on `DEEPCOLLIDE_HOST:DEEPCOLLIDE_PORT`."""

from __future__ import annotations

import uvicorn

from service.app import create_app
from service.settings import ServiceSettings


def main() -> None:
    """Read settings once (a placeholder API key stops us here), then serve until SIGTERM."""
    settings = ServiceSettings()
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        timeout_graceful_shutdown=settings.graceful_shutdown_s,
        timeout_keep_alive=settings.keep_alive_s,
        log_level="info",
        access_log=settings.access_log,
    )


if __name__ == "__main__":
    main()
