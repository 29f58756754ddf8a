"""`python launch.py serve`: the TCP hazard server (protocol: docs/protocol.md)."""

import argparse
import signal

from jtrav.errors import UsageError, existing_dir, existing_path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python launch.py serve",
        description="Serves per-pixel hazard images over TCP to flight software: each request is one grey "
                    "NavCam frame (uint8 or 12-bit uint16) of the model's size, each reply its hazard "
                    "(float16 or uint8); protocol v2 adds the frame's stereo range and attitude, which a model "
                    "on stereo geometry channels needs. Runs an exported model (launch.py export --with-encoder) with "
                    "onnxruntime, or a training run with JAX (--backend jax). SIGTERM or Ctrl-C answers "
                    "the requests in flight, then stops.")
    p.add_argument("--model", default=None, help="an .onnx exported with --with-encoder (onnxruntime backend)")
    p.add_argument("--workdir", default=None, help="a training run (with --backend jax)")
    p.add_argument("--backend", choices=("onnx", "jax"), default="onnx")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                   help="jax backend: the frame size it takes (default: the run's training frames)")
    p.add_argument("--weights", default=None, help="jax backend: DINOv2 weights, if the recorded path moved")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=5555, help="TCP port (0: any free port, printed at start)")
    p.add_argument("--max-connections", type=int, default=16,
                   help="connections served at once (and the queue's bound: one request in flight each)")
    p.add_argument("--max-frame-bytes", type=int, default=None,
                   help="largest payload accepted (default: the model's frame in uint16)")
    p.add_argument("--idle-timeout", type=float, default=60.0, help="seconds before an idle connection is closed")
    p.add_argument("--frame-timeout", type=float, default=10.0,
                   help="seconds a frame may take to arrive from its first byte")
    p.add_argument("--max-batch", type=int, default=4, help="queued frames run together in one model call")
    p.add_argument("--uint8-scale", type=float, default=1.0,
                   help="hazard that uint8 replies map to 255 (value = round(clip(hazard / scale, 0, 1) * 255))")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all cores)")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.backend == "onnx" and not args.model:
        raise UsageError("--model: required with --backend onnx (an .onnx exported with --with-encoder)")
    if args.backend == "jax" and not args.workdir:
        raise UsageError("--workdir: required with --backend jax")
    for flag, v in (("--max-connections", args.max_connections), ("--max-batch", args.max_batch)):
        if v < 1:
            raise UsageError(f"{flag} {v}: expected a positive integer")
    for flag, v in (("--idle-timeout", args.idle_timeout), ("--frame-timeout", args.frame_timeout),
                    ("--uint8-scale", args.uint8_scale)):
        if not v > 0:
            raise UsageError(f"{flag} {v}: expected a positive number")
    from jtrav.serve.backends import JaxBackend, OnnxBackend
    from jtrav.serve.server import HazardServer

    # a missing model file or run: launch.py's one line (exit 1); no or a malformed sidecar:
    # DataError (1); a features-only export or an unknown image size: UsageError (2)
    if args.backend == "onnx":
        existing_path("--model", args.model)
        backend = OnnxBackend(args.model, threads=args.threads)
    else:
        existing_dir("--workdir", args.workdir)
        backend = JaxBackend(args.workdir, input_hw=args.image_size, weights=args.weights)
    try:
        server = HazardServer(backend, host=args.host, port=args.port, max_frame_bytes=args.max_frame_bytes,
                              max_connections=args.max_connections, idle_timeout=args.idle_timeout,
                              frame_timeout=args.frame_timeout, max_batch=args.max_batch,
                              uint8_scale=args.uint8_scale)
    except OSError as e:
        raise UsageError(f"--host {args.host} --port {args.port}: cannot listen there ({e.strerror or e})") from e
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: server.shutdown())
    d = backend.describe()
    host, port = server.address
    print(f"serve: listening on {host}:{port} ({d['backend']}, encoder {d['encoder']}, frames "
          f"{d['input_hw'][1]} x {d['input_hw'][0]} W x H, max {server.max_connections} connections"
          + (", needs each frame's stereo range: protocol v2" if server.needs_range else "") + ")", flush=True)
    server.serve_forever()
    s = server.stats
    print(f"serve: stopped; {s['ok']} answered, {s['rejected']} rejected, {s['busy']} busy, "
          f"{s['timeouts']} timed out, {s['connections']} connections", flush=True)
    return 0
