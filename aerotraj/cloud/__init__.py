"""The cloud service and the drone-side client (paper, "Components", Fig. "operational model").

Transport: WebSocket (`websockets`, asyncio). Chosen over ZeroMQ because it gives TLS, per-message
size limits, close codes and keep-alives out of the box, passes HTTP proxies and carrier NATs on
LTE, and is what ground-station software already speaks. Messages are msgpack maps (protocol.py).
"""
