"""Checks of an M2020-format dataset (docs/dataset.md): every problem with its sol, file and field.

`validate_dataset(root) -> (problems, counts)`; reads only, never writes.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
from tqdm import tqdm

from input_pipeline import m2020
from jtrav.deploy import frames as rf

SPLITS = ("train", "calibration", "test")
HZ = 8.0
QUAT_TOL = 1e-3
TILT_TOL_RAD = 1e-3
SLIP_TOL = 1e-5


@dataclasses.dataclass
class Problem:
    sol: str | None
    file: str
    message: str

    def __str__(self):
        return f"{self.sol or '-'}: {self.file}: {self.message}"


class _Collector:
    def __init__(self, root):
        self.root = pathlib.Path(root)
        self.problems: list[Problem] = []

    def add(self, sol, path, message):
        p = pathlib.Path(path)
        try:
            p = p.relative_to(self.root)
        except ValueError:
            pass
        self.problems.append(Problem(sol, str(p), message))

    def error(self, sol, err: m2020.DataError):
        """DataError messages start with the file path; keep the rest as the message."""
        text = str(err)
        path, _, msg = text.partition(": ")
        self.add(sol, path, msg or text)


def _check_telemetry(c, sol, tel, path):
    n = len(tel["time"])
    if n < 2:
        c.add(sol, path, f"field 'time': {n} samples, need at least 2")
        return
    for key in m2020.TELEMETRY_FIELDS:
        bad = ~np.isfinite(tel[key])
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            c.add(sol, path, f"field {key!r}: {rows.size} samples not finite (first at sample {rows[0]})")
    t = tel["time"]
    dt = np.diff(t)
    if np.isfinite(dt).all() and (dt <= 0).any():
        k = int(np.argmax(dt <= 0))
        c.add(sol, path, f"field 'time': not strictly increasing at sample {k + 1} ({t[k]} -> {t[k + 1]})")
    elif np.isfinite(dt).all():
        rate = 1.0 / np.median(dt)
        if abs(rate - HZ) > 0.1 * HZ:
            c.add(sol, path, f"field 'time': sampled at {rate:.2f} Hz, expected {HZ:g} Hz")
    q = tel["quaternion"]
    if np.isfinite(q).all():
        norm = np.linalg.norm(q, axis=1)
        if (np.abs(norm - 1) > QUAT_TOL).any():
            c.add(sol, path, f"field 'quaternion': {(np.abs(norm - 1) > QUAT_TOL).sum()} samples not unit length")
        elif np.isfinite(tel["tilt"]).all():
            roll, pitch, _ = rf.quat_to_euler(q)
            err = np.abs(rf.tilt(roll, pitch) - tel["tilt"])
            if (err > TILT_TOL_RAD).any():
                c.add(sol, path, f"field 'tilt': differs from arccos(cos roll cos pitch) of the quaternion by up to "
                                 f"{err.max():.2e} rad")
    s = tel["slip"]
    if np.isfinite(s).all() and ((s < 0) | (s > 1)).any():
        c.add(sol, path, f"field 'slip': values outside [0, 1] (min {s.min():.3f}, max {s.max():.3f})")
    if "segment_slip" in tel:
        need = ("segment_dp_wo", "segment_dp_vo", "segment_dist_wo", "segment_index")
        if any(k not in tel for k in need):
            c.add(sol, path, f"fields {need}: required with 'segment_slip'")
            return
        with np.errstate(all="ignore"):
            s_re = np.linalg.norm(tel["segment_dp_wo"] - tel["segment_dp_vo"], axis=1) / tel["segment_dist_wo"]
        if s_re.shape != tel["segment_slip"].shape or not np.allclose(s_re, tel["segment_slip"], atol=SLIP_TOL):
            c.add(sol, path, "field 'segment_slip': not |segment_dp_wo - segment_dp_vo| / segment_dist_wo")
        idx = tel["segment_index"]
        if idx.shape != (n,) or idx.min() < 0 or idx.max() >= len(tel["segment_slip"]):
            c.add(sol, path, "field 'segment_index': shape or range does not match the segments")
        elif np.isfinite(s).all() and not np.allclose(s, tel["segment_slip"][idx], atol=SLIP_TOL):
            c.add(sol, path, "field 'slip': not the slip of each sample's segment (segment_slip[segment_index])")


def _check_frames(c, sol, s, tel, bits, *, images):
    path = s.path / "frames.json"
    frames = s.frames
    t = np.array([f.time for f in frames])
    if len(frames) == 0:
        c.add(s.name, path, "no frames")
        return 0
    if (np.diff(t) <= 0).any():
        c.add(s.name, path, f"field 'time': frame times not strictly increasing at frame {int(np.argmax(np.diff(t) <= 0)) + 1}")
    if tel is not None and len(tel["time"]) and np.isfinite(tel["time"]).all():
        out = (t < tel["time"][0] - 1e-6) | (t > tel["time"][-1] + 1e-6)
        if out.any():
            c.add(s.name, path, f"field 'time': {out.sum()} frames outside the telemetry span")
    for f in frames:
        if abs(np.linalg.norm(f.quaternion) - 1) > QUAT_TOL:
            c.add(s.name, path, f"field 'quaternion' [frame {f.index}]: not unit length")
        if not images:
            for p in (f.left, f.right) + ((f.range,) if f.range is not None else ()):
                if not p.is_file():
                    c.add(s.name, p, "file is missing")
            continue
        for side, p, model in (("left", f.left, f.left_model), ("right", f.right, f.right_model)):
            try:
                im = m2020.load_image(p)
            except m2020.DataError as e:
                c.error(s.name, e)
                continue
            if im.shape != (model.height, model.width):
                c.add(s.name, p, f"image is {im.shape[1]}x{im.shape[0]}, the {side} camera model is {model.width}x{model.height}")
            if bits is not None and (im.dtype == np.uint8) != (bits == 8):
                c.add(s.name, p, f"{im.dtype} pixels but sol.json says image_bits {bits}")
            elif bits == 12 and im.max() > 4095:
                c.add(s.name, p, "12-bit image has values above 4095")
        if f.range is not None:
            try:
                r = f.load_range()
                if r.shape != (f.left_model.height, f.left_model.width):
                    c.add(s.name, f.range, f"range image is {r.shape}, left camera is {(f.left_model.height, f.left_model.width)}")
                elif (r[np.isfinite(r)] < 0).any():
                    c.add(s.name, f.range, "negative range")
            except m2020.DataError as e:
                c.error(s.name, e)
    return len(frames)


def _check_models(c, s):
    path = s.path / "cameras.json"
    for name, pair in s.cameras.items():
        for side, m in zip(("left", "right"), pair):
            uv = np.array([[(m.width - 1) / 2.0, (m.height - 1) / 2.0]])
            o, d = m.unproject(uv)
            back = m.project(o + 5.0 * d) if np.isfinite(d).all() else np.full((1, 2), np.nan)
            if not np.isfinite(back).all() or np.abs(back - uv).max() > 1e-3:
                c.add(s.name, path, f"field {name}.{side}: the image centre does not project back through the model")


def _check_truth(c, s, n_frames):
    tr = s.truth
    try:
        h = tr.height
        if not np.isfinite(h).all():
            c.add(s.name, tr.path / "terrain.npz", "field 'height': not finite")
        if not tr.cell_m > 0:
            c.add(s.name, tr.path / "terrain.npz", "field 'cell_m': must be > 0")
        tr.config
        rocks = tr.rocks
        for col in ("x", "y", "diameter", "height"):
            if col not in rocks:
                c.add(s.name, tr.path / "rocks.csv", f"column {col!r} is missing")
        sun = tr.sun
        if len(sun.get("frame", ())) != n_frames:
            c.add(s.name, tr.path / "sun.csv", f"{len(sun.get('frame', ()))} rows, the sol has {n_frames} frames")
        iv = tr.intervals
        if iv is not None:
            tel = s.telemetry
            if not (np.array_equal(iv["start_time"], tel.get("segment_start_time"))
                    and np.array_equal(iv["end_time"], tel.get("segment_end_time"))):
                c.add(s.name, tr.path / "intervals.npz", "fields 'start_time', 'end_time': not the telemetry's "
                      "segment_start_time, segment_end_time")
            n_cls = len(tr.class_names)
            if n_cls and not ((iv["class"] >= 0) & (iv["class"] < n_cls)).all():
                c.add(s.name, tr.path / "intervals.npz", f"field 'class': indices outside the {n_cls} classes of config.json")
    except m2020.DataError as e:
        c.error(s.name, e)


def validate_dataset(root, *, images=True, progress=False):
    """All problems found (a list of Problem) and per-sol counts (a list of dicts)."""
    c = _Collector(root)
    root = pathlib.Path(root)
    try:
        manifest = m2020.read_manifest(root)
    except m2020.DataError as e:
        c.error(None, e)
        return c.problems, []
    counts = []
    for entry in tqdm(manifest["sols"], desc="validate", unit="sol", disable=not progress):
        name = entry["name"]
        if entry.get("split") is not None and entry["split"] not in SPLITS:
            c.add(name, "manifest.json", f"field 'split' {entry['split']!r} is not one of {SPLITS}")
        s = m2020.Sol(root, name, entry["region"], entry.get("split"))
        if not s.path.is_dir():
            c.add(name, "manifest.json", f"names sol {name!r} but the folder {name}/ is missing")
            continue
        row = dict(sol=name, region=entry["region"], split=entry.get("split"), frames=None, telemetry=None, truth=False)
        bits, synthetic = None, False
        try:
            info = s.info
            bits = info.get("image_bits")
            synthetic = bool(info.get("synthetic"))
            if info.get("name", name) != name:
                c.add(name, s.path / "sol.json", f"field 'name' is {info['name']!r}, the manifest says {name!r}")
        except m2020.DataError as e:
            c.error(name, e)
        tel = None
        try:
            tel = s.telemetry
            _check_telemetry(c, name, tel, s.path / "telemetry.npz")
            row["telemetry"] = len(tel["time"])
        except m2020.DataError as e:
            c.error(name, e)
        try:
            _check_models(c, s)
            row["frames"] = _check_frames(c, name, s, tel, bits, images=images)
        except m2020.DataError as e:
            c.error(name, e)
        if s.truth is not None:
            row["truth"] = True
            _check_truth(c, s, row["frames"] or 0)
        if synthetic and not (s.path / "done.json").is_file():
            c.add(name, s.path / "done.json", "missing: the sol was not finished")
        counts.append(row)
    return c.problems, counts
