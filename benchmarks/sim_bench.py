"""Rendering speed of the synthetic world, per preset, against the ray-casting lower bound.

    python benchmarks/sim_bench.py                # ci, default and full (full: one frame, extrapolated)
    python benchmarks/sim_bench.py --presets ci default --frames 4

For each preset: one sol's terrain, then stereo frames rendered from poses along its path.
Reported: seconds per frame and per megapixel (both cameras), march steps per ray, and the ratio of
the render time to a lower bound = rays x (steps per ray actually taken) x (the measured time of
one bare vectorised march step: advance, mirror into the grid, cell index, one gather, compare,
on as many rays: what the NumPy march `raymarch.march_reference` cannot beat), and the NumPy
reference's march time over the compiled march's (`raymarch.march`, same rays, same bits). The
per-sol time is measured for ci and default (a whole sol, files included); full is extrapolated
(one sol's terrain + plan + physics, plus frames x the frame time). Single process.
"""

import argparse
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from jtrav.deploy import frames as fr  # noqa: E402
from jtrav.sim import camera, raymarch, render, run, world  # noqa: E402


def bare_step_seconds(g, n, *, reps=20):
    """Seconds per ray of one minimal vectorised march step on n rays."""
    rng = np.random.default_rng(0)
    u = rng.uniform(0, g.shape[0] - 2, n).astype(np.float32)
    v = rng.uniform(0, g.shape[1] - 2, n).astype(np.float32)
    du, dv, e, de, t = (rng.standard_normal(n).astype(np.float32) for _ in range(5))
    packed = np.ascontiguousarray(g.packed)
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        uu, vv = raymarch._reflect(u + t * du, g.shape[0]), raymarch._reflect(v + t * dv, g.shape[1])
        k = uu.astype(np.int32) * np.int32(g.shape[1] - 1) + vv.astype(np.int32)
        hit = (e + t * de) <= np.take(packed, k, axis=0)[:, 0]
        t = t + 0.01 * hit
        best = min(best, time.perf_counter() - t0)
    return best / n


def bench_preset(preset, frames, seed):
    cfg = run.resolve_config(preset, None)
    rng = world.sol_rng(seed, 0)
    t0 = time.perf_counter()
    terr, path, ph, segs, *_ = world.plan_and_drive(rng, cfg, "delta_front", tries=1)
    t_phys = time.perf_counter() - t0
    cam = camera.from_config(cfg)
    left, _ = camera.navcam_pair(**cam)
    rays = camera.pixel_rays(**cam)
    pixel_rad = float(1.0 / np.linalg.norm(np.cross(left.A, left.H)))
    t0 = time.perf_counter()
    scene = render.make_scene(terr, tile_m=cfg.render.tile_m)
    el, az = 50.0, 110.0
    sv = render.sun_vector_site(el, az)
    scene.set_sun(el, az, sv)
    t_scene = time.perf_counter() - t0
    idx = np.linspace(0, len(path["x"]) - 1, frames + 2).astype(int)[1:-1]
    times, march_times, ref_times, steps, n_rays = [], [], [], 0, 0
    for i in idx:
        R = fr.euler_to_matrix(ph["u"][i, 1], ph["u"][i, 2], ph["yaw"][i])
        O = render._to_site(rays[0].reshape(-1, 3), R, ph["p_true"][i])
        D = render._to_site(rays[1].reshape(-1, 3), R, None)
        t0 = time.perf_counter()
        render.render_pair(scene, rays, R, ph["p_true"][i], sv, el, cfg, rng, pixel_rad=pixel_rad)
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        _, st = raymarch.march(scene.grid, O, D, t_near=cfg.render.t_near_m, t_far=cfg.render.t_far_m,
                               floor_rad=cfg.render.step_floor_px * pixel_rad, max_iter=cfg.render.max_iter,
                               refine_iter=cfg.render.refine_iter, far_m=cfg.render.far_m)
        march_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        raymarch.march_reference(scene.grid, O, D, t_near=cfg.render.t_near_m, t_far=cfg.render.t_far_m,
                                 floor_rad=cfg.render.step_floor_px * pixel_rad, max_iter=cfg.render.max_iter,
                                 refine_iter=cfg.render.refine_iter, far_m=cfg.render.far_m)
        ref_times.append(time.perf_counter() - t0)
        steps += st["steps"]
        n_rays += st["rays"]
    per_frame = float(np.median(times))
    rays_per_frame = n_rays // len(idx)
    spr = steps / n_rays
    t_step = bare_step_seconds(scene.grid, rays_per_frame)
    lower = rays_per_frame * spr * t_step
    row = dict(preset=preset, size=f"{left.width}x{left.height}", frame_s=per_frame,
               s_per_mpx=per_frame / (rays_per_frame / 1e6), steps_per_ray=spr, ns_per_bare_step=t_step * 1e9,
               lower_s=lower, ratio=per_frame / lower, march_ratio=float(np.median(march_times)) / lower,
               ref_ratio=float(np.median(ref_times)) / float(np.median(march_times)),
               phys_s=t_phys, scene_s=t_scene)
    if preset in ("ci", "default"):
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            st = world.simulate_sol(tmp, cfg, seed, 0, "delta_front", None)
            row["sol_s"] = time.perf_counter() - t0
            row["sol_frames"] = st["frames"]
    else:
        frames_per_sol = float(np.mean(cfg.sol_length_m)) * 1.1 / cfg.drive.frame_spacing_m + 1
        row["sol_s"] = t_phys + t_scene + frames_per_sol * (per_frame + 0.1 * per_frame)
        row["sol_frames"] = int(frames_per_sol)
    row["world_s"] = row["sol_s"] * cfg.n_sols
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description="synthetic-world rendering benchmark")
    ap.add_argument("--presets", nargs="+", default=["ci", "default", "full"])
    ap.add_argument("--frames", type=int, default=3, help="frames timed per preset (full: 1)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = [bench_preset(p, 1 if p == "full" else args.frames, args.seed) for p in args.presets]
    print(f"{'preset':8s} {'image':>9s} {'s/frame':>8s} {'s/Mpx':>7s} {'steps/ray':>9s} {'ns/step':>7s} "
          f"{'bound s':>8s} {'x bound':>7s} {'march x':>7s} {'ref/jit':>7s} {'s/sol':>7s} {'frames':>6s} {'world':>9s}")
    for r in rows:
        world_t = r["world_s"]
        world_str = f"{world_t / 3600:.1f} h" if world_t > 3600 else f"{world_t:.0f} s"
        print(f"{r['preset']:8s} {r['size']:>9s} {r['frame_s']:8.3f} {r['s_per_mpx']:7.2f} {r['steps_per_ray']:9.1f} "
              f"{r['ns_per_bare_step']:7.1f} {r['lower_s']:8.3f} {r['ratio']:7.1f} {r['march_ratio']:7.1f} {r['ref_ratio']:7.1f} "
              f"{r['sol_s']:7.1f} {r['sol_frames']:6d} {world_str:>9s}")
    print("s/Mpx counts the pixels of both cameras; 'x bound' = frame time / (rays x steps/ray x bare step), "
          "'march x' the same for the march alone; 'ref/jit' the NumPy reference march (march_reference) "
          "over the compiled one, same rays; world = s/sol x sols, one process"
          + ("; full: extrapolated from one frame" if "full" in args.presets else ""))


if __name__ == "__main__":
    main()
