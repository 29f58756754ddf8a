"""Deterministic writers: the same arrays give the same bytes (no timestamps), written atomically
(a `.part` name, then a rename: a file under its final name is always whole); `remove_stale_parts`
for what a killed writer left, and `die_with_parent` for worker processes. Used by the simulator and
the features job alike (neither owns them); and `git_commit`, the checkout's commit that runs,
exports and tables record."""

import io
import subprocess
import json
import os
import pathlib
import zipfile

import cv2
import numpy as np

_EPOCH = (1980, 1, 1, 0, 0, 0)


def _atomic(path, data: bytes):
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _plain(obj):
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_json(path, obj):
    _atomic(path, (json.dumps(_plain(obj), indent=1, allow_nan=False) + "\n").encode())


def write_npz(path, arrays: dict, *, compress=True):
    """An .npz that np.load reads, with fixed zip timestamps so equal arrays give equal bytes."""
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for name in arrays:
            info = zipfile.ZipInfo(name + ".npy", date_time=_EPOCH)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            arr = io.BytesIO()
            np.lib.format.write_array(arr, np.require(arrays[name], requirements="C"), allow_pickle=False)
            zf.writestr(info, arr.getvalue())
    _atomic(path, buf.getvalue())


def write_npy(path, array):
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.require(array, requirements="C"), allow_pickle=False)
    _atomic(path, buf.getvalue())


def write_png(path, image):
    ok, enc = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"could not encode {path}")
    _atomic(path, enc.tobytes())


def write_csv(path, columns: dict, *, fmt=".6f"):
    names = list(columns)
    n = len(next(iter(columns.values()))) if columns else 0
    lines = [",".join(names)]
    for i in range(n):
        row = []
        for k in names:
            v = columns[k][i]
            row.append(str(int(v)) if isinstance(v, (bool, np.bool_, int, np.integer)) else format(float(v), fmt))
        lines.append(",".join(row))
    _atomic(path, ("\n".join(lines) + "\n").encode())


def die_with_parent(parent_pid: int | None = None) -> None:
    """In a worker process (a pool initializer): be killed (SIGKILL) when the process that started
    it dies; `parent_pid` (that process's pid) catches a parent that died before this call.

    A killed job's workers would otherwise go on writing into the folder the rerun is rewriting.
    Linux only (prctl PR_SET_PDEATHSIG); elsewhere a no-op."""
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:  # the parent died before the call
        os._exit(1)


def remove_stale_parts(folder, suffixes=(".part",)) -> None:
    """Delete temporary files an interrupted run left directly in `folder` (never whole files)."""
    folder = pathlib.Path(folder)
    if folder.is_dir():
        for f in folder.iterdir():
            if f.is_file() and f.name.endswith(tuple(suffixes)):
                f.unlink(missing_ok=True)


_REPO = pathlib.Path(__file__).resolve().parents[1]


def git_commit(repo=_REPO, *, short: bool = False) -> str:
    """The checkout's HEAD ('+dirty' when tracked files differ), the COMMIT file of a source
    snapshot (`git archive HEAD`, which a long sweep can run from while the checkout moves on), or
    'unknown' outside git."""
    repo = pathlib.Path(repo)
    if (repo / "COMMIT").is_file() and not (repo / ".git").exists():
        return (repo / "COMMIT").read_text().strip()
    try:
        sha = subprocess.run(["git", "-C", str(repo), "rev-parse", *(["--short"] if short else []), "HEAD"],
                             capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "") if sha else "unknown"
