"""What a serving process holds: the settings, the loaded Detector, the gates, readiness."""

from __future__ import annotations

import asyncio
import gc
import logging
import time

import numpy as np

from .admission import Gate, InferencePool
from .errors import retry_later
from .observability import Metrics, watch_event_loop
from .parse import Limits
from .settings import Settings

log = logging.getLogger("service")
WARMUP_POINTS = 2048


class ServiceState:
    """The loaded detector and the gates in front of it: read-only per request, hence stateless serving."""

    def __init__(self, settings: Settings, metrics: Metrics):
        self.settings, self.metrics = settings, metrics
        self.detector = None
        self.limits: Limits | None = None
        self.ready = False
        self.broken = False  # the warm-up failed: not live, so an orchestrator restarts us
        self.readers = Gate(
            settings.max_body_readers, settings.retry_after_s, "body reading places", metrics.reading.set
        )
        self.pool = InferencePool(
            settings.max_concurrent, settings.queue_size, settings.retry_after_s, metrics.admitted.set
        )
        self._warmup: asyncio.Task | None = None
        self._watch: asyncio.Task | None = None

    def load(self) -> None:
        """Load the checkpoint and derive the request limits (blocking; no warm-up).

        A checkpoint that cannot serve raises model.detector.CheckpointError naming the file; a
        device that is not there, model.detector.DeviceError.
        """
        from model.detector import Detector  # imports torch: only when serving

        path = self.settings.checkpoint
        d = self.detector = Detector.load(
            path, threads=self.settings.torch_threads or None, device=self.settings.device
        )
        self.limits = Limits(
            d.min_points, self.settings.max_points, d.gripper.max_opening, self.settings.max_batch_clouds
        )
        self.metrics.model.info({"name": d.name, "checkpoint_hash": d.checkpoint_hash})
        log.info(
            "loaded checkpoint %s (%s, sha256 %s) on %s",
            path or "shipped default",
            d.name,
            d.checkpoint_hash[:12],
            d.device,
        )

    async def start(self) -> None:
        self._watch = asyncio.create_task(watch_event_loop(self.metrics))
        await asyncio.get_running_loop().run_in_executor(None, self.load)
        self._warmup = asyncio.create_task(self._warm_up())

    async def _warm_up(self) -> None:
        cloud = (
            np.random.default_rng(0)
            .uniform(-0.05, 0.05, (max(WARMUP_POINTS, self.limits.min_points), 3))
            .astype(np.float32)
        )
        started = time.perf_counter()
        try:
            with self.pool.admission():
                (detection,), _ = await self.pool.run(self.detector.detect_batch, [cloud])
            if len(detection.grasps) == 0:
                raise RuntimeError("the warm-up detection found no grasps at all: the weights are broken")
        except Exception:
            self.broken = True
            log.exception("warm-up detection failed; the service stays not ready and reports not live")
            return
        # What is loaded now lives as long as the process: keep it out of the collector's full passes,
        # which otherwise walk torch's hundreds of thousands of objects while holding the GIL, and so
        # the event loop. Only the young generations are collected first: a full gc.collect() here is
        # such a pass (~100-200 ms on 2 cores), the one hold of the loop above 100 ms a load test saw;
        # the few older cycles it would free (30 after a warm-up) are frozen instead, once.
        gc.collect(1)
        gc.freeze()
        self.ready = True
        log.info("warm-up done in %.2f s; ready", time.perf_counter() - started)

    async def stop(self) -> None:
        self.ready = False
        for task in (self._warmup, self._watch):
            if task is not None and not task.done():
                task.cancel()
        # In-flight requests have finished or were answered 503 (uvicorn drains them first); let the workers end too.
        await asyncio.get_running_loop().run_in_executor(None, self.pool.shutdown)

    def require_ready(self) -> None:
        if not self.ready:
            raise retry_later(
                "the model is still warming up, or the service is stopping; retry shortly", self.settings.retry_after_s
            )
