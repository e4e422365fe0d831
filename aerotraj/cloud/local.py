"""The cloud service on loopback, in a background thread of this process (its sessions still run
in worker processes): what `aerotraj demo`, the benches and the tests run against."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path


class LocalService:
    """A CloudService on 127.0.0.1 (a free port) with its own event loop in a thread.

    `start()` / `stop()` (idempotent), or `with LocalService(dir, config) as svc:`, which also
    registers a drone "aerotraj-drone" whose token is `svc.token`. `config`: a ServiceConfig, or a
    dict of pipeline settings for every session."""

    DRONE = "aerotraj-drone"

    def __init__(self, data_dir: Path, config=None, ssl=None):
        from aerotraj.cloud.server import CloudService, ServiceConfig

        if config is None or isinstance(config, dict):
            config = ServiceConfig(pipeline_config=config or {})
        self.data, self.ssl = Path(data_dir), ssl
        self.service = CloudService(self.data, config)
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.url, self.port, self.token, self._running = None, None, None, False

    def start(self) -> "LocalService":
        from aerotraj.cloud.server import WORKER_START_TIMEOUT_S

        self.thread.start()
        # The first service of a process also starts the workers' fork server, which imports their libraries.
        self.port = self.call(self.service.start("127.0.0.1", 0, ssl=self.ssl), timeout=WORKER_START_TIMEOUT_S)
        self.url = f"{'wss' if self.ssl else 'ws'}://127.0.0.1:{self.port}"
        self._running = True
        return self

    def call(self, coro, timeout: float = 60):
        """Run a coroutine on the service's loop and wait for its result."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def add(self, drone: str) -> str:
        """Register a drone; its token."""
        return self.service.registry.add(drone)

    def logged(self, session: str) -> dict[int, bytes]:
        """The frames a session's durable log holds, by seq."""
        from aerotraj.cloud.log import SessionLog

        d = self.data / "sessions" / session
        return SessionLog(d).read() if d.exists() else {}

    def stop(self) -> None:
        if not self._running:
            return
        self._running = False
        self.call(self.service.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=10)

    def __enter__(self):
        self.start()
        self.token = self.add(self.DRONE)
        return self

    def __exit__(self, *exc):
        self.stop()
