"""Reader of M2020-format driving data (docs/dataset.md): `open_dataset(root) -> Dataset`.

Everything is lazy: opening reads manifest.json and checks that each sol folder exists; a sol's
telemetry, frames, camera models and truth are read on first access, images on load_*().
Nothing is ever written. Bad input raises `DataError` (a ValueError) naming the file and field.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import numpy as np

from jtrav.deploy.cahvore import CameraModel
from jtrav.deploy import frames as rf
from jtrav.errors import DataError, read_json

FORMAT = "jtrav-m2020"
FORMAT_VERSIONS = (1,)
TELEMETRY_FIELDS = {"time": (), "position": (3,), "quaternion": (4,), "accel": (3,), "rocker_bogie": (4,),
                    "tilt": (), "slip": ()}


# DataError and the JSON reader live in jtrav/errors.py; `DataError` stays importable from here


def _field(d, key, path, kind=None):
    if not isinstance(d, dict) or key not in d:
        raise DataError(f"{path}: field {key!r} is missing")
    v = d[key]
    if kind is not None and not isinstance(v, kind):
        raise DataError(f"{path}: field {key!r} must be {kind.__name__ if isinstance(kind, type) else kind}, got {v!r}")
    return v


def _vector(v, n, path, key):
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{path}: field {key!r} is not numeric") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise DataError(f"{path}: field {key!r} must be {n} finite numbers, got {v!r}")
    return a


def load_image(path):
    """A grayscale PNG as uint8 or uint16 (fully decoded, so truncated files fail here)."""
    from PIL import Image
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file is missing")
    try:
        with Image.open(path) as im:
            im.load()
            a = np.asarray(im)
    except (OSError, ValueError, SyntaxError) as e:
        raise DataError(f"{path}: unreadable image ({e})") from None
    if a.ndim != 2 or a.dtype not in (np.uint8, np.uint16):
        raise DataError(f"{path}: expected an 8- or 16-bit grayscale image, got shape {a.shape} dtype {a.dtype}")
    return a


def load_npy(path, what="array"):
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} file is missing")
    try:
        return np.load(path, allow_pickle=False)
    except Exception as e:  # a damaged header fails in many ways (ValueError, SyntaxError, ...): all mean a bad file
        raise DataError(f"{path}: unreadable {what} ({type(e).__name__}: {e})") from None


def load_npz(path, what="arrays"):
    """All arrays of an .npz, read eagerly (the file is closed on return)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} file is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # truncated or bit-flipped: BadZipFile, zlib.error, a bad CRC, a bad .npy header...
        raise DataError(f"{path}: unreadable {what} ({type(e).__name__}: {e})") from None


def load_telemetry(path):
    """The telemetry dict, shape-checked: the contract fields plus any extra arrays the file holds."""
    tel = load_npz(path, "telemetry")
    n = None
    for key, tail in TELEMETRY_FIELDS.items():
        if key not in tel:
            raise DataError(f"{path}: field {key!r} is missing")
        a = tel[key]
        if n is None:
            n = a.shape[0] if a.ndim else -1
        if a.shape != (n, *tail) or not np.issubdtype(a.dtype, np.number):
            raise DataError(f"{path}: field {key!r} has shape {a.shape} dtype {a.dtype}, expected {(n, *tail)} numbers")
        tel[key] = a.astype(np.float64)
    return tel


@dataclasses.dataclass(frozen=True)
class Frame:
    """One stereo pair: capture time (s), rover pose in SITE at that time, image paths, camera models (ROVER_NAV)."""

    index: int
    time: float
    position: np.ndarray
    quaternion: np.ndarray
    left: pathlib.Path
    right: pathlib.Path
    left_model: CameraModel
    right_model: CameraModel
    range: pathlib.Path | None = None

    def load_left(self) -> np.ndarray:
        return load_image(self.left)

    def load_right(self) -> np.ndarray:
        return load_image(self.right)

    def load_range(self) -> np.ndarray | None:
        """Range image (float32, metres along each pixel's ray from its origin; NaN where no ground)."""
        if self.range is None:
            return None
        r = load_npy(self.range, "range image")
        if r.ndim != 2 or not np.issubdtype(r.dtype, np.floating):
            raise DataError(f"{self.range}: range image must be a 2-D float array, got {r.shape} {r.dtype}")
        return r.astype(np.float32)

    @property
    def pose(self) -> rf.Pose:
        return rf.Pose(self.position, self.quaternion, frame="ROVER_NAV", reference="SITE")


class Truth:
    """Ground truth of a synthetic sol (arrays load on first access).

    Grid: cell (i, j) has its centre at SITE x = origin_xy[0] + i * cell_m, y = origin_xy[1] + j * cell_m;
    `height` is elevation UP (z_SITE = -height). Outside the grid the simulated world is the grid
    mirrored across its edges; `lookup` returns NaN there so that labels never use mirrored truth.
    """

    def __init__(self, path: pathlib.Path):
        self.path = pathlib.Path(path)

    @functools.cached_property
    def _terrain(self):
        t = load_npz(self.path / "terrain.npz", "truth terrain")
        for key in ("height", "classes", "expected_slip", "origin_xy", "cell_m"):
            if key not in t:
                raise DataError(f"{self.path / 'terrain.npz'}: field {key!r} is missing")
        if t["classes"].shape != t["height"].shape or t["expected_slip"].shape != t["height"].shape:
            raise DataError(f"{self.path / 'terrain.npz'}: height, classes and expected_slip differ in shape")
        if t["height"].ndim != 2 or t["origin_xy"].size != 2 or t["cell_m"].size != 1:
            raise DataError(f"{self.path / 'terrain.npz'}: fields 'height' (2-D), 'origin_xy' (2), 'cell_m' (1) have wrong shapes")
        return t

    height = property(lambda self: self._terrain["height"])
    classes = property(lambda self: self._terrain["classes"])
    expected_slip = property(lambda self: self._terrain["expected_slip"])
    origin_xy = property(lambda self: tuple(float(v) for v in self._terrain["origin_xy"].ravel()))
    cell_m = property(lambda self: float(self._terrain["cell_m"].ravel()[0]))
    shape = property(lambda self: self.height.shape)

    @functools.cached_property
    def config(self) -> dict:
        return read_json(self.path / "config.json", "truth config")

    seed = property(lambda self: self.config.get("seed"))
    class_names = property(lambda self: tuple(self.config.get("classes", ())))

    @functools.cached_property
    def rocks(self) -> dict:
        return _csv(self.path / "rocks.csv")

    @functools.cached_property
    def sun(self) -> dict:
        return _csv(self.path / "sun.csv")

    @functools.cached_property
    def trajectory(self) -> dict:
        return load_npz(self.path / "trajectory.npz", "truth trajectory")

    INTERVAL_FIELDS = ("start_time", "end_time", "expected_slip", "class")

    @functools.cached_property
    def intervals(self) -> dict | None:
        """Per VO interval (telemetry segment order): start_time, end_time, expected_slip (noise-free), class.

        None for worlds written before truth/intervals.npz existed.
        """
        path = self.path / "intervals.npz"
        if not path.exists():
            return None
        d = load_npz(path, "truth intervals")
        for key in self.INTERVAL_FIELDS:
            if key not in d:
                raise DataError(f"{path}: field {key!r} is missing")
        k = len(d["start_time"])
        if any(np.ndim(d[key]) != 1 or len(d[key]) != k for key in self.INTERVAL_FIELDS):
            raise DataError(f"{path}: fields {self.INTERVAL_FIELDS} must be 1-D of one length")
        return {key: d[key] for key in self.INTERVAL_FIELDS}

    def index(self, x, y):
        """Nearest cell (i, j) of SITE (x, y) and whether it lies on the grid."""
        x0, y0 = self.origin_xy
        i = np.rint((np.asarray(x, np.float64) - x0) / self.cell_m).astype(np.int64)
        j = np.rint((np.asarray(y, np.float64) - y0) / self.cell_m).astype(np.int64)
        inside = (i >= 0) & (i < self.shape[0]) & (j >= 0) & (j < self.shape[1])
        return np.clip(i, 0, self.shape[0] - 1), np.clip(j, 0, self.shape[1] - 1), inside

    def lookup(self, name, x, y):
        """Field `name` ('height', 'classes', 'expected_slip') at SITE (x, y): nearest cell, NaN off the grid."""
        field = {"height": self.height, "classes": self.classes, "expected_slip": self.expected_slip}[name]
        i, j, inside = self.index(x, y)
        return np.where(inside, field[i, j].astype(np.float64), np.nan)

    def height_at(self, x, y):
        return self.lookup("height", x, y)

    def z_at(self, x, y):
        return -self.lookup("height", x, y)

    def class_at(self, x, y):
        return self.lookup("classes", x, y)

    def expected_slip_at(self, x, y):
        return self.lookup("expected_slip", x, y)


def truth_lookup(truth: Truth, name: str, x, y) -> np.ndarray:
    """`truth.lookup(name, x, y)`: nearest grid cell, NaN off the grid."""
    return truth.lookup(name, x, y)


def _csv(path):
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: missing file")
    lines = path.read_text().strip().splitlines()
    if not lines:
        raise DataError(f"{path}: empty file (no header)")
    names = lines[0].split(",")
    try:
        rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]], dtype=np.float64).reshape(-1, len(names))
    except ValueError as e:
        raise DataError(f"{path}: not a numeric CSV with columns {names} ({e})") from None
    return {n: rows[:, k] for k, n in enumerate(names)}


class Sol:
    """One sol's folder. `telemetry`, `frames`, `truth` and `cameras` are read on first access."""

    def __init__(self, root: pathlib.Path, name: str, region: str, split: str | None):
        self.name, self.region, self.split = name, region, split
        self.path = pathlib.Path(root) / name

    def __repr__(self):
        return f"Sol({self.name!r}, region={self.region!r}, split={self.split!r})"

    @functools.cached_property
    def info(self) -> dict:
        return read_json(self.path / "sol.json", "sol.json")

    @functools.cached_property
    def telemetry(self) -> dict:
        return load_telemetry(self.path / "telemetry.npz")

    @functools.cached_property
    def cameras(self) -> dict:
        """name -> (left, right) CameraModels in ROVER_NAV."""
        path = self.path / "cameras.json"
        d = read_json(path, "camera models")
        if not isinstance(d, dict) or not d:
            raise DataError(f"{path}: expected an object of named stereo pairs")
        out = {}
        for name, pair in d.items():
            models = []
            for side in ("left", "right"):
                m = _field(pair, side, path, dict)
                try:
                    model = CameraModel.from_dict(m)
                except (ValueError, TypeError, KeyError) as e:
                    raise DataError(f"{path}: field {name}.{side}: invalid camera model ({e})") from None
                if model.width is None or model.height is None:
                    raise DataError(f"{path}: field {name}.{side}: width and height are required")
                models.append(model)
            out[name] = tuple(models)
        return out

    @functools.cached_property
    def frames(self) -> list[Frame]:
        path = self.path / "frames.json"
        items = read_json(path, "frames")
        if not isinstance(items, list):
            raise DataError(f"{path}: expected a list of frames")
        out = []
        for k, f in enumerate(items):
            where = f"{path} [frame {k}]"
            if not isinstance(f, dict):
                raise DataError(f"{where}: expected an object, got {type(f).__name__}")
            cam = f.get("cameras", "default")
            if cam not in self.cameras:
                raise DataError(f"{where}: field 'cameras' names {cam!r}, not in cameras.json")
            t = _field(f, "time", where, (int, float))
            if not np.isfinite(t):
                raise DataError(f"{where}: field 'time' is not finite")
            rng = f.get("range")
            out.append(Frame(index=int(f.get("index", k)), time=float(t),
                             position=_vector(_field(f, "position", where), 3, where, "position"),
                             quaternion=_vector(_field(f, "quaternion", where), 4, where, "quaternion"),
                             left=self.path / _field(f, "left", where, str), right=self.path / _field(f, "right", where, str),
                             left_model=self.cameras[cam][0], right_model=self.cameras[cam][1],
                             range=None if rng is None else self.path / str(rng)))
        return out

    @functools.cached_property
    def truth(self) -> Truth | None:
        """None for real data (no truth/ folder)."""
        return Truth(self.path / "truth") if (self.path / "truth").is_dir() else None


@dataclasses.dataclass
class Dataset:
    root: pathlib.Path
    manifest: dict
    sols: list

    def __len__(self):
        return len(self.sols)

    def __iter__(self):
        return iter(self.sols)

    def sol(self, name: str) -> Sol:
        for s in self.sols:
            if s.name == name:
                return s
        raise KeyError(name)


def read_manifest(root) -> dict:
    path = pathlib.Path(root) / "manifest.json"
    m = read_json(path, "manifest")
    if _field(m, "format", path) != FORMAT:
        raise DataError(f"{path}: field 'format' is {m['format']!r}, expected {FORMAT!r}")
    if _field(m, "format_version", path) not in FORMAT_VERSIONS:
        raise DataError(f"{path}: field 'format_version' {m['format_version']!r} is not one of {FORMAT_VERSIONS}")
    sols = _field(m, "sols", path, list)
    seen = set()
    for k, s in enumerate(sols):
        where = f"{path} [sols {k}]"
        name = _field(s, "name", where, str)
        if not name or "/" in name or "\\" in name or name.startswith("."):
            raise DataError(f"{where}: field 'name' {name!r} is not a folder name")
        if name in seen:
            raise DataError(f"{where}: sol {name!r} is listed twice")
        seen.add(name)
        _field(s, "region", where, str)
        if s.get("split") is not None and not isinstance(s["split"], str):
            raise DataError(f"{where}: field 'split' must be a string or null")
    return m


def open_dataset(root) -> Dataset:
    """Open a dataset folder (manifest.json at its root); every sol the manifest names must exist."""
    root = pathlib.Path(root)
    m = read_manifest(root)
    sols = []
    for s in m["sols"]:
        if not (root / s["name"]).is_dir():
            raise DataError(f"{root / 'manifest.json'}: names sol {s['name']!r} but {root / s['name']} is missing")
        sols.append(Sol(root, s["name"], s["region"], s.get("split")))
    return Dataset(root=root, manifest=m, sols=sols)
