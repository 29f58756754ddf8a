"""Time CameraModel.project / unproject on 1e6 points through the real Mars 2020 NavCam model.

    python benchmarks/cahvore_bench.py [--n 1000000] [--repeat 5]

Prints seconds per million points for jtrav.deploy.cahvore and, measured in the same run, for a
straightforward vectorised transcription of the same equations (written below: N x 3 vector
algebra, Newton until every point has converged), the ratio between them, and the largest
difference. JPL's cmod (C) is timed separately by the `--cmod` path, run in the throwaway
environment that has `cycahvore` (numpy < 2):
    /tmp/venv-cyc/bin/python benchmarks/cahvore_bench.py --cmod
"""

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
NAVCAM = ROOT / "tests" / "fixtures" / "m2020_navcam_left_sol629.json"


def _dot(a, b):
    return np.einsum("ni,ni->n", a, b)


def naive_project(d, P):
    C, A, H, V, O, R, E = (np.asarray(d[k], float) for k in "CAHVORE")
    O = O / np.linalg.norm(O)
    L = {1: 1.0, 2: 0.0}.get(d["mtype"], d["mparm"])
    p = P - C
    zeta = p @ O
    lam_v = p - zeta[:, None] * O
    lam = np.linalg.norm(lam_v, axis=1)
    theta = np.arctan2(lam, zeta)
    for _ in range(100):  # Newton until every point has converged
        ee = E[0] + E[1] * theta**2 + E[2] * theta**4
        de = 2 * E[1] * theta + 4 * E[2] * theta**3
        f = zeta * np.sin(theta) - lam * np.cos(theta) - (theta - np.sin(theta)) * ee
        fp = zeta * np.cos(theta) + lam * np.sin(theta) - (1 - np.cos(theta)) * ee - (theta - np.sin(theta)) * de
        step = f / fp
        theta = theta - step
        if np.max(np.abs(step)) < 1e-12:
            break
    if L == 0:
        chi = theta
    elif L > 0:
        chi = np.tan(L * theta) / L
    else:
        chi = np.sin(L * theta) / L
    chi_p = chi * (1 + R[0] + R[1] * chi**2 + R[2] * chi**4)
    u = lam_v / lam[:, None]
    ray = O + chi_p[:, None] * u
    den = ray @ A
    return np.stack([ray @ H / den, ray @ V / den], axis=1)


def naive_unproject(d, uv):
    C, A, H, V, O, R, E = (np.asarray(d[k], float) for k in "CAHVORE")
    O = O / np.linalg.norm(O)
    L = {1: 1.0, 2: 0.0}.get(d["mtype"], d["mparm"])
    f = V - uv[:, 1:2] * A
    g = H - uv[:, 0:1] * A
    ray = np.cross(f, g)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    ray *= np.sign(np.dot(np.cross(V, H), A)) * -1.0
    zeta = ray @ O
    lam_v = ray - zeta[:, None] * O
    lam = np.linalg.norm(lam_v, axis=1)
    chi_p = lam / zeta
    chi = chi_p.copy()
    for _ in range(100):
        step = (chi * (1 + R[0] + R[1] * chi**2 + R[2] * chi**4) - chi_p) / (1 + R[0] + 3 * R[1] * chi**2 + 5 * R[2] * chi**4)
        chi = chi - step
        if np.max(np.abs(step)) < 1e-12:
            break
    if L == 0:
        theta = chi
    elif L > 0:
        theta = np.arctan(L * chi) / L
    else:
        theta = np.arcsin(L * chi) / L
    shift = (theta / np.sin(theta) - 1) * (E[0] + E[1] * theta**2 + E[2] * theta**4)
    origin = C + shift[:, None] * O
    direction = np.cos(theta)[:, None] * O + np.sin(theta)[:, None] * lam_v / lam[:, None]
    return origin, direction


def _points(n, rng):
    nav = json.loads(NAVCAM.read_text())
    uv = rng.uniform([0, 0], [nav["width"] - 1, nav["height"] - 1], (n, 2))
    return nav, uv


def _best(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def run_numpy(n, repeat):
    from jtrav.deploy.cahvore import CameraModel

    rng = np.random.default_rng(0)
    nav, uv = _points(n, rng)
    model = CameraModel.from_dict(nav)
    origin, direction = model.unproject(uv)
    P = origin + rng.uniform(0.5, 50.0, (n, 1)) * direction
    per_m = 1e6 / n
    t_p, uv_fast = _best(lambda: model.project(P), repeat)
    t_pn, uv_naive = _best(lambda: naive_project(nav, P), repeat)
    t_u, (o_fast, d_fast) = _best(lambda: model.unproject(uv), repeat)
    t_un, (o_naive, d_naive) = _best(lambda: naive_unproject(nav, uv), repeat)
    print(f"NavCam CAHVORE (fisheye, mtype 2), {n} points, best of {repeat}, one process")
    print(f"project    jtrav {t_p * per_m:.3f} s/1e6   naive {t_pn * per_m:.3f} s/1e6   naive/jtrav {t_pn / t_p:.2f}x"
          f"   max |duv| {np.abs(uv_fast - uv_naive).max():.1e} px   round trip {np.abs(uv_fast - uv).max():.1e} px")
    print(f"unproject  jtrav {t_u * per_m:.3f} s/1e6   naive {t_un * per_m:.3f} s/1e6   naive/jtrav {t_un / t_u:.2f}x"
          f"   max |ddir| {np.abs(d_fast - d_naive).max():.1e}")


def run_cmod(n, repeat):
    from cycahvore import cahvore

    rng = np.random.default_rng(0)
    nav, uv = _points(n, rng)
    v = {k: np.ascontiguousarray(nav[k], dtype=float) for k in "CAHVORE"}
    v["O"] = v["O"] / np.linalg.norm(v["O"])
    args = (nav["mtype"], float(nav["mparm"]), v["C"], v["A"], v["H"], v["V"], v["O"], v["R"], v["E"], False)
    m = min(n, 20000)  # the scalar 2D->3D is called once per point from Python
    t = time.perf_counter()
    rays = [cahvore.cahvore_2d_to_3d(np.ascontiguousarray(q), *args)[:2] for q in uv[:m]]
    t_u = time.perf_counter() - t
    P = np.ascontiguousarray([o + r * u for (o, u), r in zip(rays, rng.uniform(0.5, 50.0, m))])
    P = np.ascontiguousarray(np.resize(P, (n, 3)))
    t_p, (_, uv_c, _) = _best(lambda: cahvore.cahvore_3d_to_2d_v(P, *args), repeat)
    print(f"cmod via cycahvore, {n} points: cahvore_3d_to_2d_v {t_p * 1e6 / n:.3f} s/1e6 "
          f"(C loop, also computes the 2x3 partials)")
    sys.path.insert(0, str(ROOT))  # the same points through jtrav, in this process
    from jtrav.deploy.cahvore import CameraModel

    model = CameraModel.from_dict(nav)
    t_j, uv_j = _best(lambda: model.project(P), repeat)
    print(f"jtrav project, same process and points (numpy {np.__version__}): {t_j * 1e6 / n:.3f} s/1e6   "
          f"jtrav/cmod {t_j / t_p:.2f}x   max |duv| {np.abs(uv_j - uv_c).max():.1e} px")
    print(f"cmod via cycahvore: cahvore_2d_to_3d called per point from Python {t_u * 1e6 / m:.2f} s/1e6 "
          f"(no vectorised 2D->3D in the wrapper; mostly call overhead)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000, help="points (default 1e6)")
    ap.add_argument("--repeat", type=int, default=5, help="timing repeats, best taken (default 5)")
    ap.add_argument("--cmod", action="store_true", help="time JPL cmod through cycahvore instead")
    args = ap.parse_args(argv)
    if args.cmod:
        run_cmod(args.n, args.repeat)
    else:
        sys.path.insert(0, str(ROOT))
        run_numpy(args.n, args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
