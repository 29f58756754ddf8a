"""Round trip through the hazard server for full-size 1296 x 976 NavCam frames over loopback, beside
the model's own latency measured in the same run.

    python benchmarks/serve_bench.py [--model M.onnx | --save-model M.onnx] [--requests 12] [--clients 2]
    python benchmarks/serve_bench.py --with-range [--factor 0.25 --encoder-size 112 154]   # + the range input

Without --model it exports an untrained model of the default experiment's size (texture bank at
420 x 560, the default decoder) taking 976 x 1296 frames (a minute or two on a CPU; --save-model
keeps it for the next run). Prints, for uint8 frames with float16 replies: the model's latency
(onnxruntime session.run, one frame), the client-side round trip p50 / p99 through the server,
both interleaved so they see the same machine load; the round trip of the same frames through
the same server with a model that does nothing (the protocol and copying alone), as a share of
the model's time; and the throughput with several concurrent clients.

`--with-range` also exports the same model on texture + geom-v1 tokens (the graph takes the frame's
stereo range and level rotation too; rays of the forward-pointed sol-629 NavCam, the range a ground
plane seen by it: benchmarks/deploy_bench.py) and measures, interleaved with the plain model on the
same frames: its session.run, its round trip through the server (protocol v2: the range plane
and attitude sent with each frame) and the do-nothing model's v2 round trip, each as a ratio to the
plain model's (v1). `--factor F` runs both at the NavCam frame resampled by F, `--encoder-size H W`
sets the texture bank's size (a quick check: `--factor 0.25 --encoder-size 112 154`).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
HW = (976, 1296)


def _export_default(out, *, hw=HW, encoder_size=None, camera=None) -> None:
    """An untrained default-size model; with `camera` (a CameraModel of `hw` pixels) on texture +
    geom-v1 tokens, so that its graph takes the range and level rotation too."""
    from experiments.default import get_config
    from input_pipeline import geometry
    from jtrav.export import export_predictor
    from jtrav.inference import Predictor
    from jtrav.models.encoders import build_encoder
    from jtrav.models.traversability import build_model

    config = get_config()
    kw = {} if encoder_size is None else {"image_size": tuple(encoder_size)}
    enc = build_encoder("texture", **kw)  # default 420 x 560, 30 x 40 patches
    dim = enc.dim + (geometry.DIM if camera is not None else 0)
    model = build_model(config.model, feat_dim=dim, psd_dim=16, seed=0)
    pred = Predictor(model, {}, config, enc, trained_left_model=camera,
                     geometry=geometry.NAME if camera is not None else None)
    export_predictor(pred, out, with_encoder=True, input_hw=hw)


def bench_camera(factor: float = 1.0):
    """(camera, ground range) of the deploy benchmark (the sol-629 NavCam pointed forward, 28 deg down;
    a ground plane with 2 cm noise), resampled by `factor`."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from deploy_bench import forward_navcam, ground_range

    from jtrav.realdata import geometry as rgeom

    cam = forward_navcam()
    if factor != 1.0:
        cam = rgeom.resampled_model(cam, factor)
    return cam, ground_range(cam, np.random.default_rng(0))


def _pct(a, q):
    return float(np.percentile(np.asarray(a) * 1e3, q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None, help="an .onnx exported with --with-encoder for 976 x 1296 frames")
    ap.add_argument("--save-model", default=None, help="where to keep the exported model (no --model)")
    ap.add_argument("--requests", type=int, default=12)
    ap.add_argument("--clients", type=int, nargs="+", default=[2])
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    ap.add_argument("--with-range", action="store_true",
                    help="also a model on geom-v1 tokens (range + level inputs), measured beside the plain one")
    ap.add_argument("--factor", type=float, default=1.0, help="frames of the NavCam resampled by this (with --with-range)")
    ap.add_argument("--encoder-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                    help="the texture bank's image size (default 420 x 560)")
    args = ap.parse_args()
    if args.with_range:
        return with_range(args)
    from jtrav.serve.backends import OnnxBackend
    from jtrav.serve.client import Client
    from jtrav.serve.protocol import to_unit_float
    from jtrav.serve.server import HazardServer

    tmp = tempfile.TemporaryDirectory()
    path = args.model
    if path is None:
        path = pathlib.Path(args.save_model or pathlib.Path(tmp.name) / "bench.onnx")
        t0 = time.perf_counter()
        _export_default(path)
        print(f"exported an untrained default-size model in {time.perf_counter() - t0:.0f} s")
    backend = OnnxBackend(path, threads=args.threads)
    if tuple(backend.input_hw) != HW:
        sys.exit(f"{path}: takes {backend.input_hw}, the benchmark sends {HW} frames")
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, HW, dtype=np.uint8) for _ in range(4)]
    backend(to_unit_float(frames[0])[None])  # warm-up

    srv = HazardServer(backend, port=0, max_batch=1)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    model_s, rt_s = [], []
    with Client(*srv.address, timeout=120) as c:
        c.infer(frames[0])
        for i in range(args.requests):  # interleaved, so both see the same machine load
            f = frames[i % len(frames)]
            t0 = time.perf_counter()
            backend(to_unit_float(f)[None])
            model_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            c.infer(f)
            rt_s.append(time.perf_counter() - t0)
    m50, r50 = _pct(model_s, 50), _pct(rt_s, 50)
    print(f"frames {HW[1]} x {HW[0]} uint8, float16 replies, {args.requests} requests, one client")
    print(f"model (session.run)   p50 {m50:8.1f} ms   p99 {_pct(model_s, 99):8.1f} ms")
    print(f"round trip (client)   p50 {r50:8.1f} ms   p99 {_pct(rt_s, 99):8.1f} ms")
    over = np.asarray(rt_s) - np.asarray(model_s)
    print(f"overhead p50 {np.median(over) * 1e3:.2f} ms = {100 * np.median(over) / np.median(model_s):.1f}% of "
          f"the model's time (round trip - model, paired)")
    srv.shutdown()
    thread.join()

    class NoModel:  # the server's own cost: protocol, copies, queue, float16 reply
        input_hw = HW

        def __call__(self, images_BxHxW):
            return np.zeros(images_BxHxW.shape, np.float32)
    srv = HazardServer(NoModel(), port=0, max_batch=1)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    null_s = []
    with Client(*srv.address, timeout=120) as c:
        c.infer(frames[0])
        for i in range(max(50, args.requests)):
            t0 = time.perf_counter()
            c.infer(frames[i % len(frames)])
            null_s.append(time.perf_counter() - t0)
    srv.shutdown()
    thread.join()
    print(f"round trip, no-op model p50 {_pct(null_s, 50):8.2f} ms   p99 {_pct(null_s, 99):8.2f} ms"
          f"  = {100 * np.median(null_s) / np.median(model_s):.2f}% of the model's p50 (protocol + copies)")

    for n in args.clients:
        srv = HazardServer(backend, port=0, max_batch=max(1, n))
        thread = threading.Thread(target=srv.serve_forever, daemon=True)
        thread.start()
        per = max(1, args.requests // n)

        def run(k):
            with Client(*srv.address, timeout=300) as c:
                for i in range(per):
                    c.infer(frames[(i + k) % len(frames)])
        workers = [threading.Thread(target=run, args=(k,)) for k in range(n)]
        t0 = time.perf_counter()
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        dt = time.perf_counter() - t0
        print(f"throughput, {n} client(s): {n * per / dt:6.2f} frames/s ({n * per} frames in {dt:.1f} s)")
        srv.shutdown()
        thread.join()
    tmp.cleanup()


def with_range(args) -> None:
    """The plain model and the same model reading the range, side by side on the same frames."""
    from input_pipeline import geometry
    from jtrav.serve.backends import OnnxBackend
    from jtrav.serve.client import Client
    from jtrav.serve.protocol import to_unit_float
    from jtrav.serve.server import HazardServer

    cam, rng_img = bench_camera(args.factor)
    hw = (int(cam.height), int(cam.width))
    tmp = tempfile.TemporaryDirectory()
    paths = {k: pathlib.Path(tmp.name) / f"{k}.onnx" for k in ("plain", "range")}
    t0 = time.perf_counter()
    _export_default(paths["plain"], hw=hw, encoder_size=args.encoder_size)
    _export_default(paths["range"], hw=hw, encoder_size=args.encoder_size, camera=cam)
    print(f"exported two untrained models for {hw[1]} x {hw[0]} frames in {time.perf_counter() - t0:.0f} s "
          f"(encoder {args.encoder_size or 'default 420 x 560'}); range valid on "
          f"{np.mean(np.isfinite(rng_img)):.0%} of the pixels")
    be = {k: OnnxBackend(v, threads=args.threads) for k, v in paths.items()}
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, hw, dtype=np.uint8) for _ in range(4)]
    q = np.array([0.9990482, 0.0, 0.0436194, 0.0])   # pitched 5 deg
    x = to_unit_float(frames[0])[None]
    be["plain"](x)
    be["range"](x, rng_img[None], q[None])

    class NoModel:
        input_hw, needs_range = hw, True

        def __call__(self, images_BxHxW, *a):
            return np.zeros(images_BxHxW.shape, np.float32)

    servers = {k: HazardServer(b, port=0, max_batch=1) for k, b in be.items()}
    servers["noop"] = HazardServer(NoModel(), port=0, max_batch=1)
    threads = [threading.Thread(target=s.serve_forever, daemon=True) for s in servers.values()]
    for t in threads:
        t.start()
    times = {k: [] for k in ("model", "model_range", "rt", "rt_range", "noop_v1", "noop_v2")}
    clients = {k: Client(*s.address, timeout=300) for k, s in servers.items()}
    noop_v1 = HazardServer(type("Plain", (NoModel,), {"needs_range": False})(), port=0, max_batch=1)
    tv1 = threading.Thread(target=noop_v1.serve_forever, daemon=True)
    tv1.start()
    clients["noop_v1"] = Client(*noop_v1.address, timeout=300)

    def timed(key, fn):
        t0 = time.perf_counter()
        fn()
        times[key].append(time.perf_counter() - t0)
    for i in range(args.requests):   # interleaved: every line sees the same machine load
        f = frames[i % len(frames)]
        xf = to_unit_float(f)[None]
        timed("model", lambda: be["plain"](xf))
        timed("model_range", lambda: be["range"](xf, rng_img[None], q[None]))
        timed("rt", lambda: clients["plain"].infer(f))
        timed("rt_range", lambda: clients["range"].infer(f, range_HxW=rng_img, quaternion=q))
        for _ in range(5):
            timed("noop_v1", lambda: clients["noop_v1"].infer(f))
            timed("noop_v2", lambda: clients["noop"].infer(f, range_HxW=rng_img, quaternion=q))
    for c in clients.values():
        c.close()
    for s in [*servers.values(), noop_v1]:
        s.shutdown()
    for t in [*threads, tv1]:
        t.join()
    p50 = {k: float(np.median(v)) for k, v in times.items()}
    print(f"frames {hw[1]} x {hw[0]} uint8 (+ float32 range, attitude), float16 replies, {args.requests} requests, "
          f"interleaved; geometry channels {geometry.NAME}")
    for a, b, what in (("model", "model_range", "model alone (session.run)"),
                       ("rt", "rt_range", "round trip through the server (v1 / v2)"),
                       ("noop_v1", "noop_v2", "round trip, do-nothing model (v1 / v2)")):
        print(f"  {what:42s} without range p50 {p50[a] * 1e3:8.2f} ms   with range p50 {p50[b] * 1e3:8.2f} ms   "
              f"ratio {p50[b] / p50[a]:.3f}")
    tmp.cleanup()


if __name__ == "__main__":
    main()
