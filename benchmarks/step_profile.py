"""Where the stage-1 train step's time goes, from an XLA profiler trace of the compiled step.

    python benchmarks/step_profile.py [--shapes default paper] [--batch 2] [--steps 3] [--rank general|segment]
                                      [--top 12] [--keep DIR]

For each shape set (benchmarks/train_bench.py's: the main job's and the paper's), the step that
`launch.py train` runs is compiled once, warmed up, then --steps steps run under
`jax.profiler.trace`. XLA:CPU records one event per executed thunk (a fusion, a matmul, a sort, a
while loop's body ops, a copy), named after its HLO instruction; this script reads those events
back from the trace, and from the compiled module's HLO text which instruction each is, what it
computes and which line of jtrav made it (the module's stack-frame table), and prints per step:

  by kind    matmul (a dot or a fusion around one), sort, gather/scatter, reduce, copy/transpose,
             elementwise, and the share of the step each takes;
  by part    attention, the rest of the blocks, L_rank (every losses.py function but the mask and
             multimodal losses), the other losses, the rest, forward and backward together;
  by source  the innermost jtrav function that made the instructions (e.g. `attention`,
             `_rows_searchsorted`, `Block.__call__`), forward and backward apart (the backward
             pass's instructions carry `transpose(` in their names' metadata), with the matmul
             share of each;
  top        the --top single instructions.

Thunk times are summed; XLA:CPU runs a thunk's own work on several threads but the thunks of one
step one after another, so the sum is close to the step's wall time (printed beside it). Random
batches (jtrav/fake_data.py); nothing is read from disk. --keep DIR keeps the trace (open it in
Perfetto) and the HLO text.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from train_bench import _setup, shape_args, shape_sets  # noqa: E402

from jtrav import parallel  # noqa: E402
from jtrav import train_step as ts  # noqa: E402

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = (.*?) ([a-z][a-z0-9\-]*)\((.*)$")
_COMP = re.compile(r"^(?:ENTRY\s+)?%([\w.\-]+) .*\{\s*$")
KINDS = ("matmul", "sort", "gather/scatter", "reduce", "copy/transpose", "elementwise", "control")


def parse_hlo(text: str):
    """{instruction: dict(op, comp, calls, op_name, frame)}, {computation: [opcodes]}, frames table."""
    instrs, comps, cur = {}, collections.defaultdict(list), None
    section, files, funcs, locs, frames = None, {}, {}, {}, {}
    for line in text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = line
            continue
        if section and line and line[0].isdigit():
            k, rest = line.split(" ", 1)
            k = int(k)
            if section == "FileNames":
                files[k] = rest.strip('"')
            elif section == "FunctionNames":
                funcs[k] = rest.strip('"')
            else:
                kv = dict(re.findall(r"(\w+)=(\d+)", rest))
                (locs if section == "FileLocations" else frames)[k] = {a: int(b) for a, b in kv.items()}
            continue
        m = _COMP.match(line)
        if m and not line.startswith(" "):
            cur, section = m.group(1), None
            continue
        m = _INSTR.match(line)
        if m and cur is not None:
            name, _, op, rest = m.groups()
            calls = re.findall(r"(?:calls|body|condition|to_apply)=%([\w.\-]+)", rest)
            op_name = re.search(r'op_name="([^"]*)"', rest)
            frame = re.search(r"stack_frame_id=(\d+)", rest)
            instrs[name] = dict(op=op, comp=cur, calls=calls, custom="__ynn_fusion" in rest or "__onednn" in rest,
                                op_name=op_name.group(1) if op_name else "", frame=int(frame.group(1)) if frame else None)
            comps[cur].append(op)
    return instrs, comps, dict(files=files, funcs=funcs, locs=locs, frames=frames)


def _ops_inside(name, instrs, comps, seen=None):
    seen = set() if seen is None else seen
    out = []
    for c in instrs[name]["calls"]:
        if c in seen:
            continue
        seen.add(c)
        out += comps.get(c, [])
        for other, d in instrs.items():
            if d["comp"] == c and d["calls"]:
                out += _ops_inside(other, instrs, comps, seen)
    return out


def kind_of(name, instrs, comps) -> str:
    d = instrs[name]
    ops = [d["op"]] + (_ops_inside(name, instrs, comps) if d["op"] == "fusion" else [])
    if "dot" in ops or "convolution" in ops or d["custom"]:
        return "matmul"
    if "sort" in ops:
        return "sort"
    if any(o in ops for o in ("gather", "scatter", "dynamic-slice", "dynamic-update-slice")):
        return "gather/scatter"
    if any(o in ops for o in ("reduce", "reduce-window")):
        return "reduce"
    if d["op"] in ("while", "conditional", "call", "custom-call", "all-reduce", "tuple", "get-tuple-element"):
        return "control"
    if set(ops) <= {"fusion", "copy", "transpose", "bitcast", "reshape", "parameter", "broadcast", "slice",
                    "concatenate", "pad", "constant"}:
        return "copy/transpose"
    return "elementwise"


def source_of(name, instrs, table) -> str:
    """'function (file:line)' of the innermost frame of this instruction in jtrav's code."""
    fid = instrs[name]["frame"]
    seen, first = set(), None
    while fid and fid not in seen:
        seen.add(fid)
        fr = table["frames"].get(fid)
        if fr is None:
            break
        loc = table["locs"].get(fr.get("file_location_id"))
        if loc:
            path = table["files"].get(loc.get("file_name_id"), "").replace("\\", "/")
            func = table["funcs"].get(loc.get("function_name_id"), "?")
            if "jtrav" in path.split("/"):
                return f"{func} ({os.path.basename(path)})"
            if first is None and "site-packages/" in path:  # e.g. optax's AdamW, outside jtrav
                first = f"{func} ({path.split('site-packages/', 1)[1].split('/', 1)[0]})"
        parent = fr.get("parent_frame_id")
        if parent == fid:
            break
        fid = parent
    return first or "(no source frame)"


def profile(name, s, cfg, *, steps, by_segment, keep=None):
    graphdef, pure, mesh, (batch,), loss_fn, tx, sched = _setup(s, cfg, dtype="float32", by_segment=by_segment)
    state = ts.init_state_on(mesh, tx, {k: pure[k] for k in ("decoder", "proprio")}, {"head": pure["head"]})
    batch = parallel.shard_batch(batch, mesh)
    rng = jax.random.key(0)
    step = ts.make_train_step(graphdef, loss_fn, tx, sched, mesh)
    compiled = step.lower(state, batch, rng).compile()
    hlo = compiled.as_text()
    for _ in range(2):
        state, m = compiled(state, batch, rng)
    jax.block_until_ready(m)
    walls = []
    for _ in range(steps):  # untraced, for the wall time beside the trace's sum
        t = time.perf_counter()
        state, m = compiled(state, batch, rng)
        jax.block_until_ready(m)
        walls.append(time.perf_counter() - t)
    out = keep or tempfile.mkdtemp(prefix="jtrav_profile_")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, f"{name}.hlo.txt"), "w") as f:
        f.write(hlo)
    with jax.profiler.trace(out, create_perfetto_trace=True):
        for _ in range(steps):
            state, m = compiled(state, batch, rng)
            jax.block_until_ready(m)
    trace = sorted(glob.glob(os.path.join(out, "**", "*.trace.json.gz"), recursive=True), key=os.path.getmtime)[-1]
    with gzip.open(trace) as f:
        events = json.load(f)["traceEvents"]
    instrs, comps, table = parse_hlo(hlo)
    per = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("name") in instrs:
            per[e["name"]] += float(e.get("dur", 0.0)) / 1e3 / steps  # ms per step
    # a while loop's own event spans its body's: count only the leaves
    leaves = {k: v for k, v in per.items() if instrs[k]["op"] not in ("while", "conditional", "call")}
    return dict(name=name, wall_ms=float(np.median(walls)) * 1e3, per=leaves, instrs=instrs, comps=comps,
                table=table, trace=trace if keep else None)


def part_of(source: str) -> str:
    """The step's part an instruction belongs to, from its source function."""
    if source.startswith("attention "):
        return "attention"
    if source.startswith("Block."):
        return "Block (LayerNorm, MLP, GELU)"
    if source.endswith("(losses.py)"):
        return "mask + multimodal losses" if source.startswith(("mask_loss", "multimodal_loss", "global_mean")) else "L_rank"
    if source.startswith("(no source"):
        return "no source frame"
    return "rest (in/out projection, sampling, AdamW)"


def report(r, top, log=print):
    instrs, comps, table, per = r["instrs"], r["comps"], r["table"], r["per"]
    total = sum(per.values())
    log(f"\n{r['name']}: step {r['wall_ms']:.1f} ms wall (median, untraced); traced thunks sum to {total:.1f} ms a step")
    kinds = collections.Counter()
    src = collections.defaultdict(lambda: collections.Counter())
    for k, ms in per.items():
        kd = kind_of(k, instrs, comps)
        kinds[kd] += ms
        where = source_of(k, instrs, table)
        phase = "bwd" if "transpose(" in instrs[k]["op_name"] else "fwd"
        src[(where, phase)][kd] += ms
    log(f"  {'kind':16s} {'ms':>9s} {'share':>7s}")
    for kd in KINDS:
        if kinds[kd]:
            log(f"  {kd:16s} {kinds[kd]:9.1f} {100 * kinds[kd] / total:6.1f}%")
    parts, parts_mm = collections.Counter(), collections.Counter()
    for (where, _), c in src.items():
        parts[part_of(where)] += sum(c.values())
        parts_mm[part_of(where)] += c["matmul"]
    log(f"  {'part (fwd + bwd)':40s} {'ms':>9s} {'share':>7s} {'of it matmul':>12s}")
    for p, ms in parts.most_common():
        log(f"  {p:40s} {ms:9.1f} {100 * ms / total:6.1f}% {100 * parts_mm[p] / ms:11.0f}%")
    log(f"  {'source (innermost jtrav function)':48s} {'pass':4s} {'ms':>8s} {'share':>7s} {'of it matmul':>12s}")
    rows = sorted(src.items(), key=lambda kv: -sum(kv[1].values()))
    for (where, phase), c in rows[:top]:
        ms = sum(c.values())
        log(f"  {where[:48]:48s} {phase:4s} {ms:8.1f} {100 * ms / total:6.1f}% {100 * c['matmul'] / ms:11.0f}%")
    rest = sum(sum(c.values()) for _, c in rows[top:])
    if rest:
        log(f"  {'(the other ' + str(len(rows) - top) + ')':48s} {'':4s} {rest:8.1f} {100 * rest / total:6.1f}%")
    log(f"  {'top instructions':40s} {'kind':14s} {'ms':>8s}  source")
    for k, ms in per.most_common(top) if isinstance(per, collections.Counter) else sorted(
            per.items(), key=lambda kv: -kv[1])[:top]:
        log(f"  {k[:40]:40s} {kind_of(k, instrs, comps):14s} {ms:8.1f}  {source_of(k, instrs, table)}")
    return dict(kinds=dict(kinds), total_ms=total, wall_ms=r["wall_ms"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    shape_args(ap)
    ap.add_argument("--steps", type=int, default=3, help="traced steps (times are per step)")
    ap.add_argument("--rank", choices=("general", "segment"), default="general",
                    help="L_rank by losses.rank_loss or by rank_loss_segments (config.stage1.rank_by_segment)")
    ap.add_argument("--top", type=int, default=12, help="rows of the source and instruction tables")
    ap.add_argument("--keep", default=None, help="keep the trace and HLO text in this folder")
    args = ap.parse_args(argv)
    sets, cfg = shape_sets(args.batch)
    print(f"jax {jax.__version__} ({jax.default_backend()}), {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}, "
          f"L_rank {args.rank}")
    for name in args.shapes:
        r = profile(name, sets[name], cfg, steps=args.steps, by_segment=args.rank == "segment",
                    keep=os.path.join(args.keep, name) if args.keep else None)
        report(r, args.top)
        if r["trace"]:
            print(f"  trace: {r['trace']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
