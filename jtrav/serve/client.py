"""Python client of the hazard server (protocol: docs/protocol.md). NumPy only.

    with Client("127.0.0.1", 5555, timeout=30) as c:
        hazard_HxW = c.infer(image_HxW_uint8_or_uint16)   # float32, high = hazardous
        # a model on stereo geometry channels: protocol v2 with the frame's range and attitude
        hazard_HxW = c.infer(image, range_HxW=range_m, quaternion=(w, x, y, z))
"""

from __future__ import annotations

import socket

import numpy as np

from jtrav.serve import protocol as P


class ServerError(Exception):
    """The server refused a request: `status` (protocol.Status) and its `message`."""

    def __init__(self, status: int, message: str, request_id: int):
        try:
            name = P.Status(status).name
        except ValueError:
            name = f"status {status}"
        super().__init__(f"{name}: {message}")
        self.status, self.message, self.request_id = status, message, request_id


class Client:
    """One connection, reused for every request; reconnects after the server closed it."""

    def __init__(self, host: str, port: int, *, timeout: float = 30.0):
        self.host, self.port, self.timeout = host, int(port), float(timeout)
        self._sock: socket.socket | None = None
        self._next_id = 1

    def _connect(self) -> socket.socket:
        if self._sock is None:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return self._sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _recv_exact(self, n: int) -> bytes:
        buf = bytearray(n)
        view, got = memoryview(buf), 0
        while got < n:
            k = self._sock.recv_into(view[got:])
            if k == 0:
                raise ConnectionError(f"{self.host}:{self.port}: server closed the connection mid-reply")
            got += k
        return bytes(buf)

    def infer(self, image_HxW, *, reply: str = "float16", range_HxW=None, quaternion=None) -> np.ndarray:
        """Hazard (float32, H x W) of one grey image: uint8, or uint16 holding 12-bit values.

        `range_HxW` (stereo range in metres, NaN or <= 0 where there is none) and `quaternion` (the
        rover's attitude w, x, y, z): sent as a version-2 request, which a model trained on stereo
        geometry channels needs; without them the request is version 1.

        `reply`: 'float16' (the hazard) or 'uint8' (scaled by the server: coarser, half the bytes).
        Raises ServerError when the server refuses the image, ConnectionError / OSError when the
        connection fails (the next call reconnects)."""
        fmt = {"float16": P.ReplyFormat.FLOAT16, "uint8": P.ReplyFormat.UINT8}.get(reply)
        if fmt is None:
            raise ValueError(f"reply must be 'float16' or 'uint8', got {reply!r}")
        rid = self._next_id
        self._next_id = (self._next_id + 1) & 0xFFFFFFFF or 1
        data = P.encode_request(image_HxW, request_id=rid, reply_format=fmt, range_HxW=range_HxW,
                                quaternion=quaternion)
        try:
            sock = self._connect()
            sock.sendall(data)
            rep = P.parse_reply(self._recv_exact(P.REPLY.size))
            payload = self._recv_exact(rep.payload_bytes)
            message = self._recv_exact(rep.message_bytes).decode("utf-8", "replace")
        except BaseException:
            self.close()
            raise
        if rep.status != P.Status.OK:
            if rep.status in P.CLOSES:
                self.close()
            raise ServerError(rep.status, message, rep.request_id)
        if rep.request_id != rid:
            self.close()
            raise ConnectionError(f"reply to request {rep.request_id}, expected {rid}")
        return P.decode_hazard(rep, payload)
