"""The HTTP face of Detector: `uvicorn service.app:app` serves it (settings from GDN_* variables).

Stateless: nothing survives a request, so any number of replicas can run behind a balancer.
Startup loads the checkpoint (a checkpoint that cannot serve fails startup with one error naming
the file); a warm-up detection then runs in the background and only after it does
/v2/health/ready answer 200. A request goes: routes (HTTP) -> admission (reading places, body
timeout) -> parse (body to clouds and options) -> Detector (checks, then inference in the pool)
-> response; refusals are service.errors.Refusal, rendered by its handlers.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from importlib.metadata import version

from fastapi import FastAPI

from .docs import install_docs
from .document import build_openapi
from .errors import install_handlers
from .observability import Metrics, ObservabilityMiddleware, configure_logging
from .routes import router
from .schemas import FRAME_DOC
from .settings import Settings
from .state import ServiceState

log = logging.getLogger("service")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    configure_logging(settings.log_level)
    metrics = Metrics()
    state = ServiceState(settings, metrics)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        from model.detector import CheckpointError, DeviceError

        try:
            await state.start()
        except (CheckpointError, DeviceError) as exc:
            log.critical("cannot serve: %s", exc)
            raise
        yield
        await state.stop()

    app = FastAPI(
        title="GDN grasp detection",
        version=version("gdn-grasp"),
        description="A point cloud in, ranked 6-DoF parallel-jaw grasps out (GDN, CoRL 2020).\n\n" + FRAME_DOC,
        lifespan=lifespan,
        docs_url=None,  # service.docs serves both pages with local assets
        redoc_url=None,
    )
    app.state.service = state
    app.add_middleware(ObservabilityMiddleware, metrics=metrics, retry_after_s=settings.retry_after_s)
    install_handlers(app)
    app.include_router(router)
    install_docs(app)
    app.openapi = lambda: build_openapi(app, state.limits, settings)
    return app


app = create_app()
