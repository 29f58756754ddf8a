"""Train-step time, FLOPs and achieved FLOP/s against this machine's measured matmul peak.

    python benchmarks/train_bench.py [--shapes default paper] [--batch N] [--dtype float32|bfloat16]
    python benchmarks/train_bench.py --loop [--shapes default] [--loop-steps 100] [--loop-repeat 3]
    python benchmarks/train_bench.py --xla-flags=--xla_cpu_experimental_ynn_fusion_type= [--repeat 3]

For each shape set, one stage-1 train step (decoder + proprio encoder, all three losses, AdamW,
over every local device) is compiled once; FLOPs per step come from XLA's own cost analysis of
the compiled step (`compiled.cost_analysis()["flops"]`); the median time of --steps steps after
a warm-up gives steps/s and FLOP/s. The peak is a large square `jnp.dot` in the same dtype timed
in the same run (best of --repeat), so the ratio compares like with like on one machine.
  default  the main job's shapes: texture tokens 17 x 23 x 48, experiments/default.py's decoder.
  paper    the paper's: DINOv2 ViT-L/14 tokens 37 x 37 x 1024, the ~5.7M-parameter default
           decoder (width 320, depth 4), the pipeline's default row maxima (P = 2048 track
           pixels, 1024 mask pixels, 256 negatives, 8 segments).
  smoke    CI's: experiments/smoke.py's 32-wide decoder on the ci world's 8 x 11 x 48 tokens.
Random batches (jtrav/fake_data.py); nothing is read from disk. --rank both times the step with
L_rank by losses.rank_loss and by losses.rank_loss_segments (config.stage1.rank_by_segment; the
batches' track slips are then their segments', as the features job writes them) one after the other.

--xla-flags FLAGS runs this script in child processes (XLA reads its flags once per process),
alternately without and with FLAGS added to XLA_FLAGS, --repeat rounds, and prints each step's
median time both ways and their ratio (the other flags are passed on to the children).

--loop times the training loop's host side instead, in steps/s over --loop-steps steps, each
step putting a host batch on the devices as `jtrav.train.run_stage` does: `per-step` reads every
step's metrics one step late (so at most one step is queued: the loop before the log window),
`window` is run_stage's loop (ts.make_logged_step, the window read and checked every
config.log_every steps). The two alternate --loop-repeat times; medians and their ratio.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from jtrav import objectives, parallel  # noqa: E402
from jtrav import train_step as ts  # noqa: E402
from jtrav.configs import load_config  # noqa: E402
from jtrav.fake_data import fake_batch  # noqa: E402
from jtrav.models.traversability import init_params  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def shape_sets(paper_batch):
    cfg = load_config(os.path.join(ROOT, "experiments", "default.py"))
    ms = cfg.data.max_sizes
    default = dict(model=cfg.model.to_dict(), grid=(17, 23), dim=48, psd=297, image_hw=(240, 320),
                   sizes=dict(P=ms.track, S=ms.seg, M=ms.neg, Q=ms.mask, R=ms.dense), batch=cfg.data.batch_size)
    paper_model = dict(cfg.model.to_dict(), width=320, depth=4, heads=5, ref_grid=(37, 37))
    paper = dict(model=paper_model, grid=(37, 37), dim=1024, psd=297, image_hw=(960, 1280),
                 sizes=dict(P=2048, S=8, M=256, Q=1024, R=1024),
                 batch=paper_batch or (2 if jax.default_backend() == "cpu" else 32))
    smoke_cfg = load_config(os.path.join(ROOT, "experiments", "smoke.py"))
    ss = smoke_cfg.data.max_sizes
    smoke = dict(model=smoke_cfg.model.to_dict(), grid=(8, 11), dim=48, psd=297, image_hw=(112, 154),
                 sizes=dict(P=ss.track, S=ss.seg, M=ss.neg, Q=ss.mask, R=ss.dense), batch=smoke_cfg.data.batch_size)
    return {"default": default, "paper": paper, "smoke": smoke}, cfg


def shape_args(ap):
    """--shapes and --batch, as the benchmarks built on these shape sets take them."""
    ap.add_argument("--shapes", nargs="+", default=["default", "paper"], choices=["default", "paper", "smoke"])
    ap.add_argument("--batch", type=int, default=None, help="global batch of the paper shapes (default 2 on CPU)")


def matmul_peak(dtype, n, repeat):
    """Best-of-repeat FLOP/s of an n x n x n matmul (2 n^3 flops)."""
    a = jax.random.normal(jax.random.key(0), (n, n), dtype)
    b = jax.random.normal(jax.random.key(1), (n, n), dtype)
    f = jax.jit(lambda x, y: jnp.dot(x, y, preferred_element_type=dtype))
    f(a, b).block_until_ready()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return 2.0 * n ** 3 / best, best


def _setup(s, cfg, *, dtype, n_batches=1, by_segment=False):
    """(graphdef, pure params, mesh, host batches, loss_fn, tx, sched) for one shape set."""
    import ml_collections

    mcfg = ml_collections.ConfigDict(dict(s["model"], dtype=dtype))
    graphdef, pure = init_params(mcfg, feat_dim=s["dim"], psd_dim=s["psd"], seed=0)
    mesh = parallel.make_mesh()
    n_dev = mesh.devices.size
    B = s["batch"] - s["batch"] % n_dev or n_dev
    feats_dtype = np.float16 if dtype == "float32" else jnp.bfloat16
    batches = []
    for i in range(n_batches):
        b = fake_batch(np.random.default_rng(i), batch_size=B, grid=s["grid"], dim=s["dim"], psd_dim=s["psd"],
                       image_hw=s["image_hw"], feats_dtype=feats_dtype, **s["sizes"])
        b["example_mask"][:] = True
        if by_segment:  # each track pixel labelled with its interval's slip, as the features job does
            b["track_slip"] = np.take_along_axis(b["seg_slip"], b["track_seg"], axis=1).astype(np.float32)
        batches.append(b)
    s1 = cfg.stage1
    loss_fn = functools.partial(objectives.ours_loss, temperature=s1.temperature, mm_logit_scale=s1.mm_logit_scale,
                                w_mask=s1.w_mask, lambda_mm=s1.lambda_mm, rank_by_segment=by_segment)
    tx, sched = ts.make_optimizer(s1, steps=1000)
    return graphdef, pure, mesh, batches, loss_fn, tx, sched


def bench_loop(name, s, cfg, *, dtype, steps, repeat):
    """steps/s of the per-step-fetch loop and of run_stage's log-window loop, alternated."""
    from jtrav.train import check_window

    graphdef, pure, mesh, batches, loss_fn, tx, sched = _setup(s, cfg, dtype=dtype, n_batches=4)
    state = ts.init_state_on(mesh, tx, {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]})
    rng = jax.random.key(0)
    step = ts.make_train_step(graphdef, loss_fn, tx, sched, mesh)
    logged, new_window = ts.make_logged_step(step, mesh, state, parallel.shard_batch(batches[0], mesh), rng)
    log_every = int(cfg.log_every)

    def per_step(state, n):
        pending = None
        for i in range(n):
            state, metrics = step(state, parallel.shard_batch(batches[i % len(batches)], mesh), rng)
            if pending is not None:
                m = {k: float(v) for k, v in jax.device_get(pending).items()}
                assert all(np.isfinite(v) for v in m.values()), m
            pending = metrics
        jax.device_get(pending)
        return state

    def window(state, n):
        win = new_window()
        for i in range(n):
            state, win = logged(state, win, parallel.shard_batch(batches[i % len(batches)], mesh), rng)
            if (i + 1) % log_every == 0 or i + 1 == n:
                check_window(name, jax.device_get(win))
                win = new_window()
        return state

    loops = {"per-step": per_step, "window": window}
    for fn in loops.values():  # compile and warm up
        state = fn(state, 2)
    rates, cpu = {k: [] for k in loops}, {k: [] for k in loops}
    for _ in range(repeat):
        for k, fn in loops.items():
            t, c = time.perf_counter(), time.process_time()
            state = fn(state, steps)
            jax.block_until_ready(state)
            rates[k].append(steps / (time.perf_counter() - t))
            cpu[k].append((time.process_time() - c) / steps)
    med = {k: float(np.median(v)) for k, v in rates.items()}
    # CPU seconds per step of this process (host and XLA:CPU threads): on a shared CPU it moves
    # less with other processes' load than wall time does
    cpu_med = {k: float(np.median(v)) for k, v in cpu.items()}
    return dict(name=name, batch=batches[0]["feats"].shape[0], log_every=log_every, steps=steps, rates=rates,
                per_step=med["per-step"], window=med["window"], ratio=med["window"] / med["per-step"],
                cpu_per_step=cpu_med["per-step"], cpu_window=cpu_med["window"])


def bench(name, s, cfg, *, dtype, steps, warmup, by_segment=False):
    graphdef, pure, mesh, (batch,), loss_fn, tx, sched = _setup(s, cfg, dtype=dtype, by_segment=by_segment)
    n_dev = mesh.devices.size
    B = batch["feats"].shape[0]
    state = ts.init_state_on(mesh, tx, {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]})
    batch = parallel.shard_batch(batch, mesh)
    rng = jax.random.key(0)
    step = ts.make_train_step(graphdef, loss_fn, tx, sched, mesh)
    t = time.perf_counter()
    compiled = step.lower(state, batch, rng).compile()
    t_compile = time.perf_counter() - t
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan")))  # per device program under shard_map
    flops_total = flops * n_dev
    for _ in range(warmup):
        state, m = compiled(state, batch, rng)
    jax.block_until_ready(m)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        state, m = compiled(state, batch, rng)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    dt = float(np.median(times))
    n_dec = sum(int(x.size) for x in jax.tree.leaves(pure["decoder"]))
    return dict(name=name, batch=B, tokens=s["grid"][0] * s["grid"][1], dim=s["dim"], decoder_params=n_dec,
                compile_s=t_compile, step_s=dt, steps_per_s=1.0 / dt, flops_per_step=flops_total,
                flops_per_s=flops_total / dt, loss=float(m["loss"]))


def compare_flags(args, argv):
    """Step times of child runs of this script, alternately with XLA_FLAGS as the caller has them
    and with args.xla_flags added; medians per shape set and their ratio."""
    import re
    import subprocess

    child = [a for i, a in enumerate(argv) if not (a.startswith("--xla-flags") or (i and argv[i - 1] == "--xla-flags"))]
    child = [sys.executable, os.path.abspath(__file__), *child, "--repeat", "1"]
    base = os.environ.get("XLA_FLAGS", "")
    variants = {"without": base, "with": f"{base} {args.xla_flags}".strip()}
    times = {k: {} for k in variants}
    for r in range(args.repeat):
        for k, flags in variants.items():
            out = subprocess.run(child, env=dict(os.environ, XLA_FLAGS=flags), capture_output=True, text=True)
            if out.returncode != 0:
                raise SystemExit(f"train_bench with XLA_FLAGS={flags!r} failed:\n{out.stderr[-2000:]}")
            for line in out.stdout.splitlines():
                m = re.match(r"^(\w+(?: seg)?)\s+\d+\s+\d+\s+\d+\s+[\d,]+\s+[\d.]+\s+([\d.]+)", line)
                if m:
                    times[k].setdefault(m.group(1), []).append(float(m.group(2)))
            print(f"round {r + 1} {k:7s} XLA_FLAGS={flags!r}: " + ", ".join(
                f"{n} {v[-1]:.1f} ms" for n, v in times[k].items()), flush=True)
    for n in times["without"]:
        a, b = float(np.median(times["without"][n])), float(np.median(times["with"][n]))
        print(f"{n:12s} step without {a:9.1f} ms, with {b:9.1f} ms: {a / b:.2f}x (medians of {args.repeat})")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--shapes", nargs="+", default=["default", "paper"], choices=["default", "paper", "smoke"])
    ap.add_argument("--batch", type=int, default=None,
                    help="global batch of the paper shapes (default 32 on accelerators, 2 on CPU); "
                         "the default shapes use experiments/default.py's batch")
    ap.add_argument("--dtype", default=None, choices=["float32", "bfloat16"],
                    help="compute dtype (default: bfloat16 on accelerators, float32 on CPU)")
    ap.add_argument("--steps", type=int, default=5, help="timed steps (median)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--matmul", type=int, default=None, help="peak matmul size n (default 8192 GPU, 2048 CPU)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rank", choices=("general", "segment", "both"), default="general",
                    help="L_rank by losses.rank_loss (general), by rank_loss_segments "
                         "(config.stage1.rank_by_segment), or both side by side with their ratio")
    ap.add_argument("--loop", action="store_true",
                    help="time the loop (per-step metric reads vs the log window) instead of the step")
    ap.add_argument("--loop-steps", type=int, default=100, help="steps per timed loop")
    ap.add_argument("--loop-repeat", type=int, default=3, help="alternations of the two loops (median)")
    ap.add_argument("--xla-flags", default=None, metavar="FLAGS",
                    help="time the step in child processes, alternately without and with these XLA_FLAGS "
                         "(e.g. --xla_cpu_experimental_ynn_fusion_type=), --repeat rounds, and print the ratio")
    args = ap.parse_args(argv)
    if args.xla_flags is not None:
        return compare_flags(args, argv if argv is not None else sys.argv[1:])
    backend = jax.default_backend()
    dtype = args.dtype or ("float32" if backend == "cpu" else "bfloat16")
    print(f"backend {backend}: {jax.device_count()} x {jax.devices()[0].device_kind}, compute dtype {dtype}")
    sets, cfg = shape_sets(args.batch)
    if args.loop:
        print(f"{'shapes':8s} {'batch':>5s} {'log_every':>9s} {'steps':>5s} {'per-step steps/s':>16s} "
              f"{'window steps/s':>14s} {'ratio':>6s} {'CPU ms/step':>15s}   runs (per-step | window)")
        for name in args.shapes:
            r = bench_loop(name, sets[name], cfg, dtype=dtype, steps=args.loop_steps, repeat=args.loop_repeat)
            runs = " ".join(f"{v:.2f}" for v in r["rates"]["per-step"]) + " | " + " ".join(
                f"{v:.2f}" for v in r["rates"]["window"])
            print(f"{r['name']:8s} {r['batch']:5d} {r['log_every']:9d} {r['steps']:5d} {r['per_step']:16.2f} "
                  f"{r['window']:14.2f} {r['ratio']:6.3f} {r['cpu_per_step'] * 1e3:7.1f}|{r['cpu_window'] * 1e3:7.1f}"
                  f"   {runs}", flush=True)
        return 0
    n = args.matmul or (2048 if backend == "cpu" else 8192)
    peak_dev, t_mm = matmul_peak(jnp.dtype(dtype), n, args.repeat)
    peak = peak_dev * jax.device_count()  # the same matmul on every device at once
    print(f"matmul peak: {n}^3 {dtype} in {t_mm * 1e3:.2f} ms = {peak_dev / 1e12:.3f} TFLOP/s per device")
    print(f"{'shapes':8s} {'batch':>5s} {'tokens':>6s} {'D':>5s} {'decoder':>9s} {'compile s':>9s} {'step ms':>9s} "
          f"{'steps/s':>8s} {'GFLOP/step':>10s} {'TFLOP/s':>8s} {'% peak':>7s}")
    kinds = {"general": [False], "segment": [True], "both": [False, True]}[args.rank]
    for name in args.shapes:
        got = {}
        for by_segment in kinds:
            r = got[by_segment] = bench(name, sets[name], cfg, dtype=dtype, steps=args.steps, warmup=args.warmup,
                                        by_segment=by_segment)
            label = r["name"] + (" seg" if by_segment else "")
            # FLOP/s of the segment form are of its own (smaller) program: compare step times
            print(f"{label:8s} {r['batch']:5d} {r['tokens']:6d} {r['dim']:5d} {r['decoder_params']:9,d} "
                  f"{r['compile_s']:9.1f} {r['step_s'] * 1e3:9.1f} {r['steps_per_s']:8.2f} {r['flops_per_step'] / 1e9:10.1f} "
                  f"{r['flops_per_s'] / 1e12:8.3f} {100 * r['flops_per_s'] / peak:6.1f}%", flush=True)
        if len(got) == 2:
            print(f"  {name}: step by segment {got[True]['step_s'] * 1e3:.1f} ms vs general {got[False]['step_s'] * 1e3:.1f} ms: "
                  f"{got[False]['step_s'] / got[True]['step_s']:.2f}x; the general step's FLOPs at the segment step's "
                  f"time: {100 * got[False]['flops_per_step'] / got[True]['step_s'] / peak:.1f}% of peak", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
