"""`python -m service` (or `gdn-serve`): serve service.app:app with the GDN_* settings."""

from __future__ import annotations

import uvicorn

from .settings import Settings


def main() -> None:
    settings = Settings()
    uvicorn.run(
        "service.app:app",
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        # service.access logs each request with its request id; uvicorn's line would repeat it without.
        access_log=False,
        timeout_graceful_shutdown=settings.shutdown_timeout_s,
    )


if __name__ == "__main__":
    main()
