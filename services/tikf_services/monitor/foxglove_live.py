"""The monitor's live Foxglove WebSocket server (``--foxglove HOST:PORT``), with Foxglove's official SDK.

It speaks the ``foxglove.websocket.v1`` protocol: Foxglove (desktop or web: "Open connection" → "Foxglove
WebSocket" → ``ws://HOST:PORT``) lists its channels and subscribes. It serves the same Foxglove messages the
recording holds (:mod:`foxglove_view`) and the tikf messages the monitor receives, as JSON on their key
(``tikf/<session>/<stream>``). It has **no authentication and no encryption**: it binds 127.0.0.1 unless told
otherwise. A channel is advertised when its first message comes; at most :data:`MAX_CHANNELS` of them.
"""

from __future__ import annotations

import json
import logging
from collections import Counter

import foxglove
from foxglove import Schema

from tikf.errors import TikfError

log = logging.getLogger("tikf.monitor.foxglove")

MAX_CHANNELS = 256  # topics the server advertises; more are counted and dropped
MESSAGE_BACKLOG = 1024  # messages buffered per client (the oldest dropped when a client is slow)


class LiveServer:
    """A Foxglove WebSocket server on ``host:port`` (port 0: any free one, see :attr:`port`), in its own SDK
    context (so that nothing else of the process is served). Not thread-safe: the monitor calls it under its
    lock. ``channels`` — (topic, schema, message encoding) — and ``wire_channels`` — (key, schema name, JSON Schema)
    — are declared before the server starts (see :meth:`declare`)."""

    def __init__(self, host: str, port: int, name: str = "tikf monitor", channels=(), wire_channels=()):
        self.context = foxglove.Context()
        self.channels: dict[str, foxglove.Channel] = {}
        self.counters: Counter = Counter()
        for args in channels:
            self.declare(*args)
        for args in wire_channels:
            self.declare_wire(*args)
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                message_backlog_size=MESSAGE_BACKLOG)
        except Exception as e:  # the SDK raises its own error types for a busy port or a bad address
            raise TikfError(f"--foxglove {host}:{port}: cannot serve Foxglove's WebSocket there ({e})") from None
        self.host = host
        self._port = self.server.port

    @property
    def port(self) -> int:
        return self._port

    def declare(self, topic: str, schema: Schema, message_encoding: str):
        """``topic``'s channel, made with ``schema`` on first use (None beyond :data:`MAX_CHANNELS`, counted). The
        monitor declares the topics it knows before the server starts: the SDK's server advertises those in its first
        message to a client, while a channel made later may be advertised before it takes a subscription (the
        client's subscribe is then refused, "Unknown channel ID", and it gets nothing of that topic)."""
        ch = self.channels.get(topic)
        if ch is None:
            if len(self.channels) >= MAX_CHANNELS:
                self.counters["dropped_too_many_topics"] += 1
                return None
            ch = self.channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=message_encoding,
                                                         context=self.context)
        return ch

    def declare_wire(self, key: str, schema_name: str, json_schema: dict):
        """The channel of a tikf wire stream (JSON on its key, ``json_schema`` its JSON Schema)."""
        if key in self.channels:
            return self.channels[key]
        schema = Schema(name=schema_name, encoding="jsonschema", data=json.dumps(json_schema).encode())
        return self.declare(key, schema, "json")

    def log(self, topic: str, schema: Schema, message_encoding: str, data: bytes, log_time_ns: int) -> None:
        """Send one encoded message on ``topic`` (its channel made, with ``schema``, on first use)."""
        ch = self.declare(topic, schema, message_encoding)
        if ch is None:
            return
        ch.log(data, log_time=int(log_time_ns))
        self.counters["sent"] += 1

    def log_wire(self, key: str, msg, recv_ns: int, schema_name: str, json_schema: dict) -> None:
        """Send a tikf wire message as JSON on its key (``json_schema`` its channel's JSON Schema)."""
        ch = self.declare_wire(key, schema_name, json_schema)
        if ch is None:
            return
        ch.log(msg.model_dump_json().encode(), log_time=int(recv_ns))
        self.counters["sent"] += 1

    def close(self) -> None:
        for ch in self.channels.values():
            try:
                ch.close()
            except Exception:  # already gone with the server
                pass
        self.server.stop()
        log.info("foxglove server on %s:%d stopped (%s)", self.host, self.port, dict(self.counters))
