"""The hazard server's wire protocol, versions 1 and 2 (docs/protocol.md is the reference; NumPy only).

One TCP connection carries any number of request/reply pairs, one at a time. All integers are
little-endian. A request is a 24-byte header and `payload_bytes` of pixels (row-major, `width`
pixels per row); a version-2 request has a 24-byte extension after the header (range type,
attitude flag, `range_bytes`, the attitude quaternion) and, after the pixels, `range_bytes` of
the frame's stereo range (float32 metres, NaN or <= 0 = no stereo), which a model trained on
stereo geometry channels needs. A reply is a 32-byte header (version = the request's),
`payload_bytes` of hazard and `message_bytes` of UTF-8 text (empty on success).
"""

from __future__ import annotations

import enum
import struct
from typing import NamedTuple

import numpy as np

VERSION = 1          # what a client sends when it has no range (and every reply to a v1 request)
VERSION_RANGE = 2    # a request with the extension (range plane, attitude)
VERSIONS = (VERSION, VERSION_RANGE)
REQUEST_MAGIC = b"JTRQ"
REPLY_MAGIC = b"JTRP"
REQUEST = struct.Struct("<4sHBBIIII")    # magic, version, pixel_type, reply_format, id, width, height, payload_bytes
REPLY = struct.Struct("<4sHBBIIIIfI")    # magic, version, status, reply_format, id, width, height, payload_bytes, scale, message_bytes
REQUEST_EXT = struct.Struct("<BBHI4f")   # v2: range_type, attitude, reserved (0), range_bytes, quaternion w x y z
assert REQUEST.size == 24 and REPLY.size == 32 and REQUEST_EXT.size == 24


class PixelType(enum.IntEnum):
    UINT8 = 1    # 8-bit
    UINT16 = 2   # 12-bit values 0..4095 in 16 bits


class ReplyFormat(enum.IntEnum):
    FLOAT16 = 1  # IEEE half, the hazard itself
    UINT8 = 2    # round(clip(hazard / scale, 0, 1) * 255); hazard ~= value / 255 * scale


class RangeType(enum.IntEnum):
    NONE = 0     # no range plane (range_bytes 0)
    FLOAT32 = 1  # float32 metres along the left camera's ray, NaN or <= 0 = no stereo


class Status(enum.IntEnum):
    OK = 0
    BAD_MAGIC = 1         # closes the connection
    BAD_VERSION = 2       # closes
    BAD_PIXEL_TYPE = 3    # payload skipped, connection kept
    BAD_REPLY_FORMAT = 4  # payload skipped, kept
    BAD_SIZE = 5          # zero width/height or not the model's size: payload skipped, kept
    TOO_LARGE = 6         # payload over the server's maximum: closes (payload not read)
    BAD_PAYLOAD = 7       # payload_bytes != width * height * bytes per pixel: closes;
                          # uint16 values over 4095: kept
    BUSY = 8              # too many connections or a full queue: closes
    TIMEOUT = 9           # a frame did not arrive in time: closes
    INTERNAL = 10         # the model failed on this frame: kept
    SHUTTING_DOWN = 11    # the server is stopping: closes
    NEEDS_RANGE = 12      # the model reads stereo geometry channels and the request has no range plane: kept
    BAD_RANGE = 13        # v2 range_type / attitude flag unknown, or the quaternion is not a rotation: kept


CLOSES = {Status.BAD_MAGIC, Status.BAD_VERSION, Status.TOO_LARGE, Status.BAD_PAYLOAD, Status.BUSY,
          Status.TIMEOUT, Status.SHUTTING_DOWN}
BYTES_PER_PIXEL = {PixelType.UINT8: 1, PixelType.UINT16: 2}
RANGE_BYTES_PER_PIXEL = {RangeType.NONE: 0, RangeType.FLOAT32: 4}
_DTYPE = {PixelType.UINT8: np.dtype("<u1"), PixelType.UINT16: np.dtype("<u2")}
_UNIT = {PixelType.UINT8: np.float32(1.0 / 255.0), PixelType.UINT16: np.float32(1.0 / 4095.0)}


class Request(NamedTuple):
    magic: bytes
    version: int
    pixel_type: int
    reply_format: int
    request_id: int
    width: int
    height: int
    payload_bytes: int


class Extension(NamedTuple):
    """A version-2 request's 24 bytes after the header (a v1 request: `NO_EXTENSION`)."""
    range_type: int
    attitude: int          # 0: none (the rover is taken as level), 1: `quaternion` is the attitude
    reserved: int
    range_bytes: int
    qw: float
    qx: float
    qy: float
    qz: float

    @property
    def quaternion(self):
        return None if self.attitude != 1 else np.array([self.qw, self.qx, self.qy, self.qz], np.float64)


NO_EXTENSION = Extension(0, 0, 0, 0, 1.0, 0.0, 0.0, 0.0)


class Reply(NamedTuple):
    magic: bytes
    version: int
    status: int
    reply_format: int
    request_id: int
    width: int
    height: int
    payload_bytes: int
    scale: float
    message_bytes: int


class ProtocolError(Exception):
    """A request the server rejects: `status` says why, `message` in words."""

    def __init__(self, status: Status, message: str):
        super().__init__(f"{status.name}: {message}")
        self.status, self.message = status, message


def pixel_type_of(image) -> PixelType:
    dt = np.asarray(image).dtype
    if dt == np.uint8:
        return PixelType.UINT8
    if dt == np.uint16:
        return PixelType.UINT16
    raise ValueError(f"image dtype {dt}: the protocol carries uint8 or uint16 (12-bit) pixels")


def encode_request(image_HxW, *, request_id: int, reply_format=ReplyFormat.FLOAT16, range_HxW=None,
                   quaternion=None) -> bytes:
    """Header + payload of one grey image (uint8, or uint16 holding 12-bit values): version 1, or
    version 2 when `range_HxW` (stereo range in metres, NaN or <= 0 = none, same size) or
    `quaternion` (w, x, y, z: the rover's attitude) is given."""
    img = np.asarray(image_HxW)
    if img.ndim != 2:
        raise ValueError(f"image must be H x W, got shape {img.shape}")
    pt = pixel_type_of(img)
    payload = np.ascontiguousarray(img, dtype=_DTYPE[pt]).tobytes()
    h, w = img.shape
    v2 = range_HxW is not None or quaternion is not None
    head = REQUEST.pack(REQUEST_MAGIC, VERSION_RANGE if v2 else VERSION, pt, int(reply_format),
                        request_id & 0xFFFFFFFF, w, h, len(payload))
    if not v2:
        return head + payload
    rng = b""
    if range_HxW is not None:
        r = np.asarray(range_HxW)
        if r.shape != img.shape:
            raise ValueError(f"range of shape {r.shape} for an image of shape {img.shape}: they must match")
        rng = np.ascontiguousarray(r, dtype="<f4").tobytes()
    q = (1.0, 0.0, 0.0, 0.0) if quaternion is None else tuple(float(v) for v in np.asarray(quaternion).reshape(4))
    ext = REQUEST_EXT.pack(RangeType.FLOAT32 if rng else RangeType.NONE, 0 if quaternion is None else 1, 0,
                           len(rng), *q)
    return head + ext + payload + rng


def parse_request(header: bytes) -> Request:
    return Request(*REQUEST.unpack(header))


def parse_extension(data: bytes) -> Extension:
    return Extension(*REQUEST_EXT.unpack(data))


def check_header(req: Request, *, max_frame_bytes: int, model_hw=None, ext: Extension = NO_EXTENSION,
                 needs_range: bool = False) -> None:
    """Raise ProtocolError for a header the server refuses, in the order docs/protocol.md gives.
    `ext`: a v2 request's extension; `needs_range`: the model reads stereo geometry channels."""
    if req.magic != REQUEST_MAGIC:
        raise ProtocolError(Status.BAD_MAGIC, f"magic {req.magic!r}, expected {REQUEST_MAGIC!r}")
    if req.version not in VERSIONS:
        raise ProtocolError(Status.BAD_VERSION, f"protocol version {req.version}, this server speaks "
                                                f"{' and '.join(map(str, VERSIONS))}")
    if req.payload_bytes > max_frame_bytes:
        raise ProtocolError(Status.TOO_LARGE, f"payload of {req.payload_bytes} bytes is over the server's "
                                              f"maximum of {max_frame_bytes}")
    if ext.range_bytes > 2 * max_frame_bytes:
        raise ProtocolError(Status.TOO_LARGE, f"range plane of {ext.range_bytes} bytes is over the server's "
                                              f"maximum of {2 * max_frame_bytes} (float32 of its largest frame)")
    if req.pixel_type not in BYTES_PER_PIXEL:
        raise ProtocolError(Status.BAD_PIXEL_TYPE, f"pixel type {req.pixel_type}; expected 1 (uint8) or "
                                                   "2 (uint16, 12-bit)")
    expected = req.width * req.height * BYTES_PER_PIXEL[PixelType(req.pixel_type)]
    if expected > max_frame_bytes:
        raise ProtocolError(Status.TOO_LARGE, f"image of {req.width} x {req.height} pixels is over the "
                                              f"server's maximum frame of {max_frame_bytes} bytes")
    if req.payload_bytes != expected:
        raise ProtocolError(Status.BAD_PAYLOAD, f"payload_bytes {req.payload_bytes} != width {req.width} x "
                                                f"height {req.height} x {BYTES_PER_PIXEL[req.pixel_type]}")
    if ext.range_type not in RANGE_BYTES_PER_PIXEL or ext.attitude not in (0, 1):
        raise ProtocolError(Status.BAD_RANGE, f"range_type {ext.range_type} / attitude {ext.attitude}; expected "
                                              "range_type 0 (none) or 1 (float32 metres), attitude 0 or 1")
    want = req.width * req.height * RANGE_BYTES_PER_PIXEL[RangeType(ext.range_type)]
    if ext.range_bytes != want:
        raise ProtocolError(Status.BAD_PAYLOAD, f"range_bytes {ext.range_bytes} != width {req.width} x height "
                                                f"{req.height} x {RANGE_BYTES_PER_PIXEL[ext.range_type]} "
                                                f"(range_type {ext.range_type})")
    if req.reply_format not in (ReplyFormat.FLOAT16, ReplyFormat.UINT8):
        raise ProtocolError(Status.BAD_REPLY_FORMAT, f"reply format {req.reply_format}; expected 1 (float16) "
                                                     "or 2 (uint8)")
    if req.width == 0 or req.height == 0:
        raise ProtocolError(Status.BAD_SIZE, f"image of {req.width} x {req.height} pixels (zero size)")
    if model_hw is not None and (req.height, req.width) != tuple(model_hw):
        raise ProtocolError(Status.BAD_SIZE, f"image of {req.width} x {req.height} (W x H); the model takes "
                                             f"{model_hw[1]} x {model_hw[0]}")
    if needs_range and ext.range_type == RangeType.NONE:
        raise ProtocolError(Status.NEEDS_RANGE, "the model reads stereo geometry channels: send a version 2 "
                                                "request with the frame's stereo range (range_type 1, float32 "
                                                "metres) and the rover's attitude (docs/protocol.md)")
    if ext.attitude == 1:
        q = ext.quaternion
        n = float(np.linalg.norm(q))
        if not (np.all(np.isfinite(q)) and abs(n - 1.0) < 1e-3):
            raise ProtocolError(Status.BAD_RANGE, f"attitude quaternion {q.tolist()} has norm {n:.6g}; expected "
                                                  "a unit quaternion (w, x, y, z)")


def extra_bytes(req: Request, ext: Extension) -> int:
    """Bytes the request carries after its header (and extension): pixels, then the range plane."""
    return req.payload_bytes + ext.range_bytes


def skippable(status: Status) -> bool:
    """After this rejection the payload length is trusted, so the server reads past it and goes on."""
    return status not in CLOSES


def decode_range(req: Request, ext: Extension, data) -> np.ndarray | None:
    """H x W float32 range (metres) of a checked v2 request, None without a range plane."""
    if ext.range_type == RangeType.NONE:
        return None
    return np.frombuffer(data, "<f4").reshape(req.height, req.width).astype(np.float32)


def decode_pixels(req: Request, payload) -> np.ndarray:
    """H x W uint8 / uint16 image of a checked request (ProtocolError for 12-bit overflow)."""
    pt = PixelType(req.pixel_type)
    img = np.frombuffer(payload, dtype=_DTYPE[pt]).reshape(req.height, req.width)
    if pt == PixelType.UINT16:
        top = int(img.max())
        if top > 4095:
            raise ProtocolError(Status.BAD_PAYLOAD, f"uint16 pixels are 12-bit (0..4095); max is {top}")
    return img


def to_unit_float(image) -> np.ndarray:
    """uint8 / 255 or uint16 (12-bit) / 4095 as float32 (the encoder's own arithmetic); floats as given."""
    x = np.asarray(image)
    if x.dtype == np.uint8:
        return x.astype(np.float32) * _UNIT[PixelType.UINT8]
    if x.dtype == np.uint16:
        return x.astype(np.float32) * _UNIT[PixelType.UINT16]
    if np.issubdtype(x.dtype, np.floating):
        return x.astype(np.float32, copy=False)
    raise ValueError(f"images must be uint8, uint16 (12-bit) or float in [0, 1]; got {x.dtype}")


def encode_hazard(hazard_HxW, reply_format, *, scale: float = 1.0) -> bytes:
    h = np.asarray(hazard_HxW, np.float32)
    if reply_format == ReplyFormat.FLOAT16:
        return h.astype("<f2").tobytes()
    q = np.rint(np.clip(h / np.float32(scale), 0.0, 1.0) * 255.0)
    return q.astype(np.uint8).tobytes()


def decode_hazard(rep: Reply, payload) -> np.ndarray:
    """float32 H x W hazard of an OK reply."""
    if rep.reply_format == ReplyFormat.FLOAT16:
        return np.frombuffer(payload, "<f2").reshape(rep.height, rep.width).astype(np.float32)
    if rep.reply_format == ReplyFormat.UINT8:
        u = np.frombuffer(payload, np.uint8).reshape(rep.height, rep.width)
        return u.astype(np.float32) * np.float32(rep.scale / 255.0)
    raise ValueError(f"reply format {rep.reply_format} unknown")


def reply_bytes(*, status: Status, request_id: int, reply_format: int = 0, hw=(0, 0), payload: bytes = b"",
                scale: float = 0.0, message: str = "", version: int = VERSION) -> bytes:
    """A reply; `version`: the request's (1 for one the server could not read as 1 or 2)."""
    msg = message.encode("utf-8")[:65535]
    return REPLY.pack(REPLY_MAGIC, int(version), int(status), int(reply_format), request_id & 0xFFFFFFFF,
                      int(hw[1]), int(hw[0]), len(payload), float(scale), len(msg)) + payload + msg


def parse_reply(header: bytes) -> Reply:
    rep = Reply(*REPLY.unpack(header))
    if rep.magic != REPLY_MAGIC:
        raise ValueError(f"reply magic {rep.magic!r}, expected {REPLY_MAGIC!r}: not a jtrav hazard server")
    return rep
