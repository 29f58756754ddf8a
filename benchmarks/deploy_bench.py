"""One planning cycle of the rover side (jtrav/deploy) at the NavCam's 1296 x 976, on one core.

Stages: project the hazard image with its range image into the height map (unproject through the
CAHVORE rays, to SITE, bin, accumulate), terrain analysis of the cost map, rank the 1,694 paths
(cost to go by Dijkstra + tree scoring), ACE check of the best path. The range image is a
ground plane with bumps seen by the real sol-629 NavCam model pointed forward 28 deg down from
1.95 m (the simulator's drive pointing); the hazard is random. The map covers 40 m x 40 m at
0.1 m (cost map 0.4 m). Prints each stage's best-of-N wall time and the projection's ratio to
its bytes-moved lower bound (input bytes read once + touched map cells written once, at the
memory bandwidth measured here by a large copy).

    python benchmarks/deploy_bench.py [--repeats 5]

`--ace` instead measures how tight ACE's bounds are against the simulator's suspension solution
(jtrav/ace_truth.py: random 10-20 deg slopes with rocks, 120 poses each, and flat ground):

    python benchmarks/deploy_bench.py --ace [--seeds 0:20]

`--hazard` measures the hazard model of the cycle with and without the range input, side by side on
one core: two untrained exports of the default experiment's model (benchmarks/serve_bench.py), one
on texture tokens, one on texture + geom-v1 tokens fed this benchmark's range image and a 5 deg
pitch; best-of-N onnxruntime time of each and their ratio, and the NumPy geometry channels alone
(input_pipeline.geometry.frame_tokens). `--factor` / `--encoder-size` shrink it for a quick check:

    python benchmarks/deploy_bench.py --hazard [--factor 0.25 --encoder-size 112 154] [--repeats 5]
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"                       # one core, before NumPy starts its pools

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jtrav.deploy import ace, costmap, frames, heightmap, planner  # noqa: E402
from jtrav.deploy.cahvore import CameraModel  # noqa: E402

MODEL = ROOT / "jtrav" / "sim" / "data" / "m2020_navcam_left_sol629.json"


def forward_navcam():
    """The 1296 x 976 NavCam-left model re-pointed forward, 28 deg down, centre 1.95 m above the ground."""
    m = CameraModel.from_dict({k: v for k, v in json.loads(MODEL.read_text()).items() if k != "source"})
    f = m.A / np.linalg.norm(m.A)
    r = m.H - (m.H @ f) * f
    r /= np.linalg.norm(r)
    p = np.deg2rad(28.0)
    f2 = np.array([np.cos(p), 0.0, np.sin(p)])
    R = np.stack([f2, [0.0, 1.0, 0.0], np.cross(f2, [0.0, 1.0, 0.0])], 1) @ np.stack([f, r, np.cross(f, r)], 0)
    return m.transformed(R, np.array([0.744, 0.553, -1.953]) - R @ m.C, frame="ROVER_NAV_FRAME")


def ground_range(model, rng):
    """Range to z = 0 (SITE = rover frame here) with 2 cm noise, NaN above the horizon and beyond 40 m."""
    o, d = model.pixel_rays()
    with np.errstate(invalid="ignore", divide="ignore"):
        t = -o[..., 2] / d[..., 2]
    t = np.where((t > 0) & (t < 40), t, np.nan) + rng.normal(0, 0.02, t.shape)
    return t.astype(np.float32)


CPU = {}


def best_of(fn, n):
    """Best wall time of n calls (and, in CPU, the best CPU time of this process: on a loaded machine
    the wall time includes waiting for a core)."""
    times, cpu = [], []
    out = None
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU[fn] = min(cpu)
    return min(times), out


def bandwidth_bytes_per_s(n_bytes=256 << 20, repeats=5):
    a = np.ones(n_bytes // 8)
    b = np.empty_like(a)
    t, _ = best_of(lambda: np.copyto(b, a), repeats)
    return 2 * n_bytes / t                      # read + write


def ace_tightness(seeds, slope_deg=(10.0, 20.0)) -> int:
    """ACE's tilt and clearance bounds against rover.solve_pose on random terrain (jtrav/ace_truth.py)."""
    from jtrav import ace_truth

    params = costmap.load_params()
    t0 = time.perf_counter()
    tilt_x, clr_x, clr, n, n_poses = [], [], [], 0, 0
    for seed in seeds:
        r = ace_truth.compare(seed, params=params, slope_deg=slope_deg)
        tilt_x.append(r["tilt_bound"] - r["tilt"])
        clr_x.append(r["clearance"] - r["clearance_bound"])
        clr.append(r["clearance"])
        n, n_poses = n + r["n"], n_poses + r["n_poses"]
    tx, cx = np.concatenate(tilt_x), np.concatenate(clr_x)
    fb, ft, safe = ace_truth.flat_clearance(params)
    print(f"ACE vs rover.solve_pose: terrain seeds {seeds.start}-{seeds.stop - 1}, planes of {slope_deg[0]:g}-{slope_deg[1]:g} deg "
          f"with 40 rocks; {n} of {n_poses} poses settled and known ({time.perf_counter() - t0:.0f} s)")
    print(f"  tilt bound - truth (deg)     : median {np.median(tx):.2f}, 10% {np.percentile(tx, 10):.2f}, "
          f"90% {np.percentile(tx, 90):.2f}, min {tx.min():.2f} ({int((tx < 0).sum())} below the truth)")
    print(f"  truth - clearance bound (m)  : median {np.median(cx):.3f}, 90% {np.percentile(cx, 90):.3f}, "
          f"min {cx.min():.3f} ({int((cx < 0).sum())} above the truth)")
    print(f"  flat ground: clearance bound {fb:.3f} m, truth {ft:.3f} m ({fb / ft:.2f} of it), {'safe' if safe else 'UNSAFE'}")
    return 0


def hazard_cost(factor: float, encoder_size, repeats: int) -> int:
    """The hazard model with vs without the range input, side by side, one onnxruntime thread."""
    import tempfile

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from serve_bench import _export_default, bench_camera

    from input_pipeline import geometry
    from jtrav.serve.backends import OnnxBackend

    cam, depth = bench_camera(factor)
    hw = (int(cam.height), int(cam.width))
    with tempfile.TemporaryDirectory() as tmp:
        paths = {k: pathlib.Path(tmp) / f"{k}.onnx" for k in ("plain", "range")}
        t0 = time.perf_counter()
        _export_default(paths["plain"], hw=hw, encoder_size=encoder_size)
        _export_default(paths["range"], hw=hw, encoder_size=encoder_size, camera=cam)
        print(f"exported two untrained models for {hw[1]} x {hw[0]} frames in {time.perf_counter() - t0:.0f} s")
        be = {k: OnnxBackend(v, threads=1) for k, v in paths.items()}
        x = np.random.default_rng(1).uniform(0, 1, (1, *hw)).astype(np.float32)
        q = np.array([[0.9990482, 0.0, 0.0436194, 0.0]])   # pitched 5 deg
        grid = tuple(be["range"].sidecar["grid"])
        res = {}
        for _ in range(2):   # alternate, so both see the same load
            res.setdefault("plain", []).append(best_of(lambda: be["plain"](x), repeats)[0])
            res.setdefault("range", []).append(best_of(lambda: be["range"](x, depth[None], q), repeats)[0])
            res.setdefault("numpy", []).append(best_of(lambda: geometry.frame_tokens(depth, cam, q[0], grid), repeats)[0])
    t = {k: min(v) for k, v in res.items()}
    print(f"hazard model, {hw[1]} x {hw[0]} frame, encoder grid {grid[0]} x {grid[1]}, best of {2 * repeats}, one thread")
    print(f"  without range (image in)                : {t['plain'] * 1e3:8.1f} ms")
    print(f"  with range (image, range, level in)     : {t['range'] * 1e3:8.1f} ms  = {t['range'] / t['plain']:.3f} x "
          f"(+{(t['range'] - t['plain']) * 1e3:.1f} ms)")
    print(f"  the {geometry.DIM} geometry channels alone (NumPy)  : {t['numpy'] * 1e3:8.1f} ms "
          f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ace", action="store_true", help="measure ACE's tightness instead of the planning cycle")
    ap.add_argument("--seeds", default="0:20", help="terrain seeds for --ace, START:STOP (default 0:20)")
    ap.add_argument("--slopes", default="10:20", help="plane slopes for --ace, LO:HI degrees (default 10:20)")
    ap.add_argument("--hazard", action="store_true",
                    help="measure the hazard model with vs without the range input instead of the cycle")
    ap.add_argument("--factor", type=float, default=1.0, help="--hazard: the frame resampled by this")
    ap.add_argument("--encoder-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                    help="--hazard: the texture bank's image size (default 420 x 560)")
    args = ap.parse_args(argv)
    if args.hazard:
        return hazard_cost(args.factor, args.encoder_size, args.repeats)
    if args.ace:
        a, b = (int(v) for v in args.seeds.split(":"))
        lo, hi = (float(v) for v in args.slopes.split(":"))
        return ace_tightness(range(a, b), (lo, hi))
    rng = np.random.default_rng(0)
    params = costmap.load_params()
    cam = forward_navcam()
    rays = heightmap.RayTable.from_model(cam)          # once per camera model, not per cycle
    depth = ground_range(cam, rng)
    hazard = rng.random(depth.shape, dtype=np.float32)
    pose = frames.Pose([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    tree = planner.build_tree(params)                  # once
    n = args.repeats

    def project():
        hm = heightmap.HeightMap.covering(-20, 20, -20, 20, cell_m=params.heightmap_cell_m)
        return hm, hm.add_image(rays, depth, pose, hazard, max_range_m=params.max_range_m)

    t_proj, (hm, counts) = best_of(project, n)
    c_proj = CPU[project]
    # the ground under the rover, which the camera cannot see (the closed loop adds it from the rover's
    # own wheels: jtrav/closed_loop.py); added outside the timed projection
    g = np.arange(-4.0, 4.0, 0.05)             # (and, for this narrow 1296 x 976 subframe, up to where it sees)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    hm.add_points(np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1))
    t_alloc, _ = best_of(lambda: heightmap.HeightMap.covering(-20, 20, -20, 20, cell_m=params.heightmap_cell_m), n)
    t_proj -= t_alloc                                  # a rover's map exists already: count the update only
    t_ta, cm = best_of(lambda: costmap.terrain_analysis(hm, params), n)
    goal = (18.0, 1.0)
    t_ctg, ctg = best_of(lambda: planner.cost_to_go(cm, goal), n)
    t_rank, r = best_of(lambda: planner.rank(tree, (0.0, 0.0, 0.0), cm, ctg, params), n)
    best = int(np.argmin(r["total"]))
    k = int(r["best_k"][best]) + 1

    def check():
        maps = ace.prepare(hm, params)
        return planner.check_path(maps, r["site"][best][:k], tree.s_S[:k], tree.turn_P[best], params)

    t_ace, res = best_of(check, n)
    total = t_proj + t_ta + t_ctg + t_rank + t_ace

    H, W = depth.shape
    touched = int(hm.known.sum())
    bytes_in = H * W * (4 + 4 + 24)                    # range, hazard (float32), ray origin + direction (float32)
    bytes_map = touched * 8 * 12                       # count, sums of z, x, y, their 6 second moments, hazard sum and count (8 B each)
    bw = bandwidth_bytes_per_s()
    bound = (bytes_in + bytes_map) / bw
    cpu = list(CPU.values())
    cpu_total = sum(cpu[i] for i in (0, 2, 3, 4, 5)) - cpu[1]
    print(f"image {W} x {H}, {counts['points']} points binned into {touched} cells of {params.heightmap_cell_m} m; "
          f"{tree.n_paths} paths; best of {n}, one core")
    print(f"  project hazard + range -> height map : {t_proj * 1e3:7.1f} ms "
          f"(lower bound {bound * 1e3:.1f} ms for {(bytes_in + bytes_map) / 1e6:.1f} MB at {bw / 1e9:.1f} GB/s: "
          f"{t_proj / bound:.0f}x; CPU {c_proj * 1e3:.1f} ms, {c_proj / bound:.0f}x)")
    print(f"  terrain analysis ({cm.shape[0]} x {cm.shape[1]} cost cells)   : {t_ta * 1e3:7.1f} ms")
    print(f"  cost to go (Dijkstra)                : {t_ctg * 1e3:7.1f} ms")
    print(f"  rank {tree.n_paths} paths                     : {t_rank * 1e3:7.1f} ms")
    print(f"  ACE check of the best path           : {t_ace * 1e3:7.1f} ms ({'passes' if res['ok'] else res['reason']})")
    print(f"  one planning cycle                   : {total * 1e3:7.1f} ms wall, {cpu_total * 1e3:.1f} ms CPU "
          f"(target < 500 ms; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
