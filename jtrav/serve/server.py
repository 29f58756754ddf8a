"""The hazard server: threads, one per connection, and one inference worker behind a bounded queue.

Bounds (all configurable): at most `max_connections` connections (one more is answered BUSY and
closed); each connection has at most one request in flight, so the queue never holds more than
`max_connections` frames and memory stays under about max_connections x (max_frame_bytes + the
float32 image and hazard); a frame over `max_frame_bytes` is refused from its header, before any
of it is read (a v2 range plane over twice that, too). A connection idle for `idle_timeout` s is closed; a frame whose bytes do not all
arrive within `frame_timeout` s of its first byte gets TIMEOUT and the connection is closed.
`shutdown()` (SIGTERM in `launch.py serve`) stops accepting, lets every connection finish the
request it is receiving or waiting on, answers it, closes, and returns from `serve_forever`.
"""

from __future__ import annotations

import dataclasses
import queue
import socket
import threading
import time

import numpy as np

from jtrav.serve import protocol as P

POLL_S = 0.1  # how often blocked threads look at the stop flag


class _Closed(Exception):
    """The peer closed the connection."""


class _Timeout(Exception):
    """A frame did not arrive in time."""


@dataclasses.dataclass
class _Job:
    image: np.ndarray  # H x W float32 in [0, 1]
    range: np.ndarray | None = None        # H x W float32 metres (protocol v2), for a model that reads it
    quaternion: np.ndarray | None = None   # the rover's attitude (w, x, y, z); None: level
    done: threading.Event = dataclasses.field(default_factory=threading.Event)
    hazard: np.ndarray | None = None
    error: str | None = None


class HazardServer:
    def __init__(self, backend, *, host: str = "127.0.0.1", port: int = 0, max_frame_bytes: int | None = None,
                 max_connections: int = 16, idle_timeout: float = 60.0, frame_timeout: float = 10.0,
                 max_batch: int = 4, uint8_scale: float = 1.0, log=print):
        self.backend, self.log = backend, log
        self.input_hw = tuple(backend.input_hw)
        self.needs_range = bool(getattr(backend, "needs_range", False))
        self.max_frame_bytes = int(max_frame_bytes or self.input_hw[0] * self.input_hw[1] * 2)
        self.max_connections, self.max_batch = int(max_connections), int(max_batch)
        self.idle_timeout, self.frame_timeout = float(idle_timeout), float(frame_timeout)
        self.uint8_scale = float(uint8_scale)
        if not self.uint8_scale > 0:
            raise ValueError(f"uint8_scale must be > 0, got {uint8_scale}")
        self._sock = socket.create_server((host, int(port)), backlog=max(8, self.max_connections))
        self._sock.settimeout(POLL_S)
        self.address = self._sock.getsockname()[:2]
        self._queue: queue.Queue[_Job] = queue.Queue(maxsize=self.max_connections)
        self._stop = threading.Event()
        self._worker_stop = threading.Event()
        self._slots = threading.BoundedSemaphore(self.max_connections)
        self._threads: set[threading.Thread] = set()
        self._lock = threading.Lock()
        self.stats = {"connections": 0, "ok": 0, "rejected": 0, "timeouts": 0, "busy": 0}

    # ------------------------------------------------------------------ lifecycle
    def shutdown(self) -> None:
        """Stop accepting and drain; safe from a signal handler or any thread."""
        self._stop.set()

    def serve_forever(self) -> None:
        worker = threading.Thread(target=self._work, name="hazard-worker", daemon=True)
        worker.start()
        try:
            while not self._stop.is_set():
                try:
                    conn, _ = self._sock.accept()
                except (socket.timeout, TimeoutError):
                    continue
                except OSError:
                    if self._stop.is_set():
                        break
                    raise
                self._count("connections")
                if not self._slots.acquire(blocking=False):
                    self._count("busy")
                    self._send_quietly(conn, P.reply_bytes(status=P.Status.BUSY, request_id=0, message=(
                        f"server at its limit of {self.max_connections} connections; retry later")))
                    conn.close()
                    continue
                t = threading.Thread(target=self._serve_connection, args=(conn,), daemon=True)
                with self._lock:
                    self._threads.add(t)
                t.start()
        finally:
            self._sock.close()
            deadline = time.monotonic() + self.frame_timeout + 30.0
            for t in list(self._threads):
                t.join(timeout=max(0.0, deadline - time.monotonic()))
            self._worker_stop.set()
            worker.join(timeout=30.0)

    def _count(self, key: str) -> None:
        with self._lock:
            self.stats[key] += 1

    # ------------------------------------------------------------------ inference
    def _work(self) -> None:
        while not (self._worker_stop.is_set() and self._queue.empty()):
            try:
                jobs = [self._queue.get(timeout=POLL_S)]
            except queue.Empty:
                continue
            while len(jobs) < self.max_batch:
                try:
                    jobs.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            try:
                images = np.stack([j.image for j in jobs])
                if self.needs_range:
                    q = np.stack([np.array([1.0, 0, 0, 0]) if j.quaternion is None else j.quaternion for j in jobs])
                    hazard = self.backend(images, np.stack([j.range for j in jobs]), q)
                else:
                    hazard = self.backend(images)
                for j, h in zip(jobs, hazard):
                    j.hazard = np.asarray(h, np.float32)
            except Exception as e:  # a model failure answers INTERNAL; the server goes on
                for j in jobs:
                    j.error = f"{type(e).__name__}: {e}"
            for j in jobs:
                j.done.set()

    # ------------------------------------------------------------------ one connection
    @staticmethod
    def _send_quietly(conn, data: bytes) -> None:
        try:
            conn.settimeout(5.0)
            conn.sendall(data)
        except OSError:
            pass

    def _recv_into(self, conn, view, deadline: float) -> None:
        got = 0
        while got < len(view):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise _Timeout()
            conn.settimeout(min(remaining, 1.0))
            try:
                n = conn.recv_into(view[got:])
            except (socket.timeout, TimeoutError):
                continue
            if n == 0:
                raise _Closed()
            got += n

    def _recv_header(self, conn) -> bytes | None:
        """The next request header; None when the peer closed, went idle, or the server is stopping
        before a request began."""
        buf = bytearray(P.REQUEST.size)
        idle_until = time.monotonic() + self.idle_timeout
        conn.settimeout(POLL_S)
        while True:
            if self._stop.is_set() or time.monotonic() >= idle_until:
                return None
            try:
                n = conn.recv_into(buf)
            except (socket.timeout, TimeoutError):
                continue
            if n == 0:
                return None
            break
        self._recv_into(conn, memoryview(buf)[n:], time.monotonic() + self.frame_timeout)
        return bytes(buf)

    def _skip(self, conn, n: int, deadline: float) -> None:
        scratch = memoryview(bytearray(min(n, 1 << 16) or 1))
        while n > 0:
            k = min(n, len(scratch))
            self._recv_into(conn, scratch[:k], deadline)
            n -= k

    def _serve_connection(self, conn) -> None:
        rid = 0
        try:
            while True:
                head = self._recv_header(conn)
                if head is None:
                    return
                deadline = time.monotonic() + self.frame_timeout
                req = P.parse_request(head)
                rid = req.request_id
                ext, ver = P.NO_EXTENSION, P.VERSION
                if req.magic == P.REQUEST_MAGIC and req.version == P.VERSION_RANGE:
                    tail = bytearray(P.REQUEST_EXT.size)   # the v2 extension, part of the header
                    self._recv_into(conn, memoryview(tail), deadline)
                    ext, ver = P.parse_extension(bytes(tail)), P.VERSION_RANGE
                try:
                    P.check_header(req, max_frame_bytes=self.max_frame_bytes, model_hw=self.input_hw, ext=ext,
                                   needs_range=self.needs_range)
                except P.ProtocolError as e:
                    self._count("rejected")
                    conn.sendall(P.reply_bytes(status=e.status, request_id=rid, message=e.message, version=ver))
                    if not P.skippable(e.status):
                        return
                    self._skip(conn, P.extra_bytes(req, ext), deadline)
                    continue
                payload = bytearray(req.payload_bytes)
                self._recv_into(conn, memoryview(payload), deadline)
                rng_data = bytearray(ext.range_bytes)
                self._recv_into(conn, memoryview(rng_data), deadline)
                try:
                    img = P.decode_pixels(req, payload)
                except P.ProtocolError as e:
                    self._count("rejected")
                    conn.sendall(P.reply_bytes(status=e.status, request_id=rid, message=e.message, version=ver))
                    continue
                job = _Job(P.to_unit_float(img), P.decode_range(req, ext, rng_data), ext.quaternion)
                try:
                    self._queue.put_nowait(job)
                except queue.Full:
                    self._count("busy")
                    conn.sendall(P.reply_bytes(status=P.Status.BUSY, request_id=rid, message="queue full",
                                               version=ver))
                    return
                job.done.wait()
                if job.error is not None:
                    self._count("rejected")
                    conn.sendall(P.reply_bytes(status=P.Status.INTERNAL, request_id=rid, message=job.error,
                                               version=ver))
                    continue
                scale = 1.0 if req.reply_format == P.ReplyFormat.FLOAT16 else self.uint8_scale
                body = P.encode_hazard(job.hazard, req.reply_format, scale=scale)
                conn.settimeout(self.frame_timeout)
                conn.sendall(P.reply_bytes(status=P.Status.OK, request_id=rid, reply_format=req.reply_format,
                                           hw=job.hazard.shape, payload=body, scale=scale, version=ver))
                self._count("ok")
        except _Timeout:
            self._count("timeouts")
            self._send_quietly(conn, P.reply_bytes(status=P.Status.TIMEOUT, request_id=rid, message=(
                f"frame incomplete after {self.frame_timeout} s")))
        except (_Closed, OSError):
            pass  # the peer went away mid-frame or mid-reply: nothing to answer
        finally:
            conn.close()
            self._slots.release()
            with self._lock:
                self._threads.discard(threading.current_thread())
