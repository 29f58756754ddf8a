"""`simulate(out, preset, seed, sols, workers)`: a whole synthetic world, parallel over sols, resumable.

A sol is finished when its done.json exists (written last) and reads; finished sols are never
redone, and a sol folder without a readable done.json is deleted and simulated again. Every file is
written under a temporary name and renamed (jtrav/files.py), so a killed run leaves no partial
file under a final name; its temporary files are removed on the rerun. Worker processes die with
the main process. `simulation.json` (written first) records what world a folder holds, so a resume
with another preset, seed or sol count is refused instead of mixing worlds. `manifest.json` is
written last.
"""

import json
import multiprocessing
import os
import pathlib
import time

import numpy as np
from tqdm import tqdm

from input_pipeline import splits
from jtrav import files
from jtrav.sim import camera, realism, render, world
from jtrav.errors import DataError, UsageError
from jtrav.sim.presets import get_config
from jtrav.deploy import frames as fr


def resolve_config(preset, sols=None):
    cfg = get_config(preset)
    if sols is not None:
        if int(sols) < 1:
            raise UsageError(f"--sols {sols}: expected an int >= 1")
        cfg.n_sols = int(sols)
    return cfg


def assign_sols(cfg, seed, *, holdout_region=None):
    """(index, name, region, split) per sol: regions in turn; splits by `input_pipeline.splits` (whole sols,
    stratified by region, or `holdout_region` all test), written with the manifest's words."""
    n = int(cfg.n_sols)
    names = [world.sol_name(i) for i in range(n)]
    regions = [cfg.regions[i % len(cfg.regions)] for i in range(n)]
    if holdout_region is not None and holdout_region not in cfg.regions:
        raise UsageError(f"--holdout-region {holdout_region!r} is not a region of preset {cfg.preset!r}: {list(cfg.regions)}")
    if cfg.splits and n >= 3:
        got = splits.assign_splits([dict(name=a, region=r, split=None) for a, r in zip(names, regions)], seed=int(seed),
                                   holdout_region=holdout_region, fractions=dict(cfg.splits))
        split_of = [splits.MANIFEST_NAME[got[a]] for a in names]
    else:
        split_of = [None] * n
    return [(i, names[i], regions[i], split_of[i]) for i in range(n)]


def _one(args):
    out, preset, sols, seed, index, region, split = args
    cfg = resolve_config(preset, sols)
    t0 = time.perf_counter()
    stats = world.simulate_sol(out, cfg, seed, index, region, split)
    return index, stats, time.perf_counter() - t0


def _identity(cfg, seed, holdout_region):
    return dict(format=world.FORMAT, format_version=world.FORMAT_VERSION, preset=cfg.preset, seed=int(seed),
                holdout_region=holdout_region, config=json.loads(json.dumps(cfg.to_dict())))


def simulate(out, preset="default", seed=0, sols=None, workers=1, *, holdout_region=None, progress=True):
    """Simulate a world into `out`; returns dict(manifest, realism, seconds, simulated, reused).

    `holdout_region`: every sol of that region is test (domain-shift evaluation); the others train/calib.
    """
    cfg = resolve_config(preset, sols)
    plan = assign_sols(cfg, seed, holdout_region=holdout_region)      # checks the region before writing anything
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ident = _identity(cfg, seed, holdout_region)
    id_path = out / "simulation.json"
    files.remove_stale_parts(out)
    if id_path.exists():
        try:
            old = json.loads(id_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise DataError(f"{id_path}: unreadable ({e}); this folder's world is unknown: use another --out "
                             "or delete the folder") from None
        if not isinstance(old, dict):
            raise DataError(f"{id_path}: expected a JSON object; use another --out or delete the folder")
        if old != json.loads(json.dumps(ident)):
            raise UsageError(f"--out {out} holds another world (simulation.json: preset {old.get('preset')!r}, seed "
                             f"{old.get('seed')!r}, {old.get('config', {}).get('n_sols')} sols, holdout region {old.get('holdout_region')!r}); "
                             f"use another --out")
    else:
        files.write_json(id_path, ident)
    stats = {i: world.load_done(out, i) for i, *_ in plan}
    todo = [(str(out), preset, sols, int(seed), i, region, split) for i, _, region, split in plan if stats[i] is None]
    t0 = time.perf_counter()
    bar = tqdm(total=len(plan), initial=len(plan) - len(todo), desc=f"simulate {preset}", unit="sol", disable=not progress)
    if workers > 1 and len(todo) > 1:
        ctx = multiprocessing.get_context("spawn")        # safe even when the caller has started jax
        with ctx.Pool(min(workers, len(todo)), initializer=files.die_with_parent,
                      initargs=(os.getpid(),)) as pool:
            for i, st, _ in pool.imap_unordered(_one, todo):
                stats[i] = st
                bar.update()
    else:
        for job in todo:
            i, st, _ = _one(job)
            stats[i] = st
            bar.update()
    bar.close()
    manifest = dict(format=world.FORMAT, format_version=world.FORMAT_VERSION, synthetic=True,
                    generator=dict(name="jtrav.sim", preset=cfg.preset, seed=int(seed)),
                    sols=[dict(name=name, region=region, split=split) for _, name, region, split in plan])
    files.write_json(out / "manifest.json", manifest)
    summary = realism.summarize([stats[i] for i, *_ in plan])
    counts = realism.split_counts([stats[i] for i, *_ in plan], [split for *_, split in plan])
    return dict(manifest=manifest, realism=summary, split_counts=counts, seconds=time.perf_counter() - t0,
                simulated=len(todo), reused=len(plan) - len(todo))


def estimate(preset="full", seed=0, sols=None):
    """Projected wall time (one core) and disk of a preset, from one sol's physics and one rendered frame."""
    cfg = resolve_config(preset, sols)
    rng = world.sol_rng(seed, 0)
    t0 = time.perf_counter()
    terr, path, ph, segs, *_ = world.plan_and_drive(rng, cfg, cfg.regions[0], tries=1)
    t_sol = time.perf_counter() - t0
    cam = camera.from_config(cfg)
    left_m, _ = camera.navcam_pair(**cam)
    rays = camera.pixel_rays(**cam)
    scene = render.make_scene(terr, tile_m=cfg.render.tile_m)
    el, az = 45.0, 120.0
    scene.set_sun(el, az, render.sun_vector_site(el, az))
    i = segs[0]["a"]
    R = fr.euler_to_matrix(ph["u"][i, 1], ph["u"][i, 2], ph["yaw"][i])
    t1 = time.perf_counter()
    left, right, rng_img, st = render.render_pair(scene, rays, R, ph["p_true"][i], render.sun_vector_site(el, az), el, cfg,
                                                  rng, pixel_rad=float(1.0 / np.linalg.norm(np.cross(left_m.A, left_m.H))))
    t_frame = time.perf_counter() - t1
    import cv2
    png = sum(len(cv2.imencode(".png", im, [cv2.IMWRITE_PNG_COMPRESSION, 3])[1]) for im in (left, right))
    frame_bytes = png + rng_img.size * 2
    mean_len = float(np.mean(cfg.sol_length_m)) * 1.1
    n_frames = int(cfg.n_sols * (mean_len / cfg.drive.frame_spacing_m + 1))
    sol_bytes = terr.height.size * 7 + 8 * 3600 * 150       # terrain truth (compressed) + telemetry/trajectory
    import resource
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024     # Linux reports KiB
    return dict(preset=preset, sols=int(cfg.n_sols), frames=n_frames, image_size=[left_m.width, left_m.height],
                peak_memory_bytes=int(peak),
                seconds_per_frame=t_frame, seconds_per_sol_physics=t_sol, march_steps_per_ray=st["steps"] / st["rays"],
                projected_seconds=cfg.n_sols * t_sol + n_frames * t_frame,
                projected_bytes=int(n_frames * frame_bytes + cfg.n_sols * sol_bytes), cpu_count=os.cpu_count())
