"""The hazard server (jtrav/serve, docs/protocol.md): 8 concurrent clients x 50 requests mixed with
malformed ones, each good answer equal to the model called directly and each bad one rejected with
its status; bounded frames, connections and queue; idle and frame timeouts; SIGTERM finishing the
request in flight (in a subprocess); a features-only model refused; the JAX backend. Protocol v2: a
model on stereo geometry channels answered from the range plane and attitude of the request (Python
and C clients), v1 requests to it refused with NEEDS_RANGE, v1 replies to v1 requests."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import ROOT
from jtrav.serve import protocol as P
from jtrav.serve.client import Client, ServerError
from ship_helpers import RAW_HW, export_random, export_random_geometry

IDLE_S, FRAME_S, MAX_CONN = 3.0, 1.0, 20  # each client thread holds up to two connections


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    out = tmp_path_factory.mktemp("serve") / "model.onnx"
    export_random(out, with_encoder=True)
    return out


@pytest.fixture(scope="module")
def backend(model_path):
    from jtrav.serve.backends import OnnxBackend

    return OnnxBackend(model_path, threads=1)


def _serving(backend, **kw):
    """A HazardServer on a free port in a thread; shut down (and the thread gone) after the yield."""
    from jtrav.serve.server import HazardServer

    srv = HazardServer(backend, port=0, idle_timeout=IDLE_S, frame_timeout=FRAME_S, **kw)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield srv
    srv.shutdown()
    t.join(timeout=30)
    assert not t.is_alive()


@pytest.fixture(scope="module")
def server(backend):
    yield from _serving(backend, max_connections=MAX_CONN)


def _direct(backend, img):
    return backend(P.to_unit_float(img)[None])[0]


def _raw(srv):
    s = socket.create_connection(srv.address, timeout=10)
    return s


def _read_reply(s):
    def exact(n):
        buf = b""
        while len(buf) < n:
            chunk = s.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf
    rep = P.parse_reply(exact(P.REPLY.size))
    payload = exact(rep.payload_bytes)
    return rep, payload, exact(rep.message_bytes).decode()


def _closed(s, wait=5.0):
    s.settimeout(wait)
    try:
        return s.recv(1) == b""
    except ConnectionResetError:
        return True


def _header(**kw):
    h, w = RAW_HW
    f = dict(magic=P.REQUEST_MAGIC, version=P.VERSION, pixel_type=1, reply_format=1, request_id=7, width=w,
             height=h, payload_bytes=w * h)
    f.update(kw)
    return P.REQUEST.pack(*f.values())


def _image(rng, dtype=np.uint8):
    top = 256 if dtype == np.uint8 else 4096
    return rng.integers(0, top, RAW_HW).astype(dtype)


# malformed request -> (bytes to send, then what happens, expected status or None for "no reply")
def _bad_cases(rng):
    h, w = RAW_HW
    good = _image(rng).tobytes()
    over = np.full(RAW_HW, 5000, np.uint16).tobytes()
    return {
        "bad_magic": (_header(magic=b"XXXX") + good, P.Status.BAD_MAGIC, True),
        "wrong_version": (_header(version=9) + good, P.Status.BAD_VERSION, True),
        "oversized_dims": (_header(width=100000, height=100000, payload_bytes=0), P.Status.TOO_LARGE, True),
        "oversized_payload": (_header(payload_bytes=1 << 31), P.Status.TOO_LARGE, True),
        "payload_mismatch": (_header(payload_bytes=w * h - 1) + good[:-1], P.Status.BAD_PAYLOAD, True),
        "zero_size": (_header(width=0, height=h, payload_bytes=0), P.Status.BAD_SIZE, False),
        "wrong_size": (_header(width=w - 2, payload_bytes=(w - 2) * h) + good[:(w - 2) * h], P.Status.BAD_SIZE, False),
        "wrong_pixel_type": (_header(pixel_type=3) + good, P.Status.BAD_PIXEL_TYPE, False),
        "wrong_reply_format": (_header(reply_format=5) + good, P.Status.BAD_REPLY_FORMAT, False),
        "12bit_overflow": (_header(pixel_type=2, payload_bytes=2 * w * h) + over, P.Status.BAD_PAYLOAD, False),
    }


def _client_thread(srv, backend, seed, results):
    """50 requests: good ones through Client (checked against the model), malformed ones on raw
    sockets, truncated frames and a client vanishing mid-frame."""
    rng = np.random.default_rng(seed)
    bad = _bad_cases(rng)
    names = sorted(bad) + ["truncated_header", "truncated_payload"]
    client = Client(*srv.address, timeout=20)
    n_good = n_bad = 0
    try:
        for i in range(50):
            if i % 3 == 2:  # one in three is malformed
                name = names[(i // 3 + seed) % len(names)]
                s = _raw(srv)
                if name == "truncated_header":
                    s.sendall(_header()[:10])
                    s.close()  # disconnects mid-header: nothing to answer
                elif name == "truncated_payload":
                    s.sendall(_header() + _image(rng).tobytes()[:100])
                    s.close()
                else:
                    data, status, closes = bad[name]
                    s.sendall(data)
                    rep, _, msg = _read_reply(s)
                    assert rep.status == status, (name, rep, msg)
                    assert msg, name
                    if status != P.Status.TOO_LARGE:
                        assert rep.request_id == 7, name
                    if closes:
                        assert _closed(s), name
                    else:  # the connection goes on: a good frame on it is answered
                        s.sendall(P.encode_request(img := _image(rng), request_id=8))
                        rep2, payload, _ = _read_reply(s)
                        assert rep2.status == P.Status.OK and rep2.request_id == 8, name
                        np.testing.assert_array_equal(P.decode_hazard(rep2, payload),
                                                      _direct(backend, img).astype(np.float16).astype(np.float32))
                    s.close()
                n_bad += 1
                continue
            dtype = np.uint16 if i % 2 else np.uint8
            img = _image(rng, dtype)
            reply = "uint8" if i % 5 == 0 else "float16"
            got = client.infer(img, reply=reply)
            ref = _direct(backend, img)
            if reply == "float16":
                np.testing.assert_array_equal(got, ref.astype(np.float16).astype(np.float32))
            else:
                want = np.rint(np.clip(ref, 0, 1) * 255).astype(np.float32) / 255
                np.testing.assert_allclose(got, want, atol=1e-6)
            n_good += 1
        results[seed] = (n_good, n_bad)
    except BaseException as e:  # noqa: BLE001 - reported by the main thread
        results[seed] = e
    finally:
        client.close()


def test_eight_concurrent_clients_mixed_with_malformed_requests(server, backend):
    results = {}
    threads = [threading.Thread(target=_client_thread, args=(server, backend, k, results)) for k in range(8)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    errors = {k: v for k, v in results.items() if isinstance(v, BaseException)}
    assert not errors, errors
    assert len(results) == 8
    n_good = sum(v[0] for v in results.values())
    assert n_good == 8 * 34 and sum(v[1] for v in results.values()) == 8 * 16
    # the server is still up and well after all that
    with Client(*server.address, timeout=10) as c:
        img = np.zeros(RAW_HW, np.uint8)
        assert c.infer(img).shape == RAW_HW
    assert server.stats["ok"] >= n_good and time.monotonic() - t0 < 120


def test_a_client_stalling_mid_frame_gets_timeout_and_is_closed(server):
    s = _raw(server)
    s.sendall(_header() + b"\0" * 10)
    t0 = time.monotonic()
    rep, _, msg = _read_reply(s)
    assert rep.status == P.Status.TIMEOUT and "incomplete" in msg
    assert FRAME_S * 0.8 < time.monotonic() - t0 < FRAME_S + 3
    assert _closed(s)


def test_idle_connections_are_closed(server):
    s = _raw(server)
    t0 = time.monotonic()
    assert _closed(s, wait=IDLE_S + 5)
    assert IDLE_S * 0.8 < time.monotonic() - t0 < IDLE_S + 4


def test_connections_over_the_limit_are_answered_busy(server):
    held = [_raw(server) for _ in range(MAX_CONN)]
    time.sleep(0.3)  # every held connection has its thread and slot
    extra = _raw(server)
    rep, _, msg = _read_reply(extra)
    assert rep.status == P.Status.BUSY and str(MAX_CONN) in msg
    for s in held:
        s.close()
    extra.close()
    time.sleep(0.3)
    with Client(*server.address, timeout=10) as c:  # slots come back
        assert c.infer(np.zeros(RAW_HW, np.uint8)).shape == RAW_HW


def test_bounds_are_set_from_the_model(server):
    h, w = RAW_HW
    assert server.max_frame_bytes == h * w * 2
    assert server._queue.maxsize == MAX_CONN


def test_client_raises_server_error_with_status(server):
    with Client(*server.address, timeout=10) as c:
        with pytest.raises(ServerError, match="BAD_SIZE.*takes 56 x 40") as e:
            c.infer(np.zeros((10, 12), np.uint8))
        assert e.value.status == P.Status.BAD_SIZE
        assert c.infer(np.zeros(RAW_HW, np.uint8)).shape == RAW_HW  # same connection goes on
        with pytest.raises(ValueError, match="uint8 or uint16"):
            c.infer(np.zeros(RAW_HW, np.float32))


def test_request_header_bytes_are_the_documented_layout():
    img = np.arange(6, dtype=np.uint16).reshape(2, 3)
    data = P.encode_request(img, request_id=0x01020304, reply_format=P.ReplyFormat.UINT8)
    assert data[:24] == bytes.fromhex("4a545251" "0100" "02" "02" "04030201" "03000000" "02000000" "0c000000")
    assert data[24:] == bytes.fromhex("000001000200030004000500")
    doc = (ROOT / "docs" / "protocol.md").read_text()
    assert "4a 54 52 51 01 00 02 02 04 03 02 01 03 00 00 00 02 00 00 00 0c 00 00 00" in doc


def _serve_proc(model, *extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "launch.py", "serve", "--model", str(model), "--port", "0",
                             "--frame-timeout", "5", *extra], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert "listening on" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
    host, port = line.split("listening on ")[1].split(" ")[0].rsplit(":", 1)
    return proc, (host, int(port))


def _vm_kb(pid):
    fields = dict(line.split(":", 1) for line in open(f"/proc/{pid}/status").read().splitlines() if ":" in line)
    return {k: int(fields[k].split()[0]) for k in ("VmRSS", "VmSize")}  # kB


def _memory_stays_bounded(pid, addr):
    """Frames claiming 1 GiB are refused from their header: the server's memory does not follow."""
    img = np.zeros(RAW_HW, np.uint8)
    with Client(*addr, timeout=30) as c:
        for _ in range(5):
            c.infer(img)  # warm: the model's buffers exist
        before = _vm_kb(pid)
        socks = [socket.create_connection(addr, timeout=10) for _ in range(15)]
        for s in socks:  # 15 x 1 GiB claimed at once, none of it sent
            s.sendall(_header(width=32768, height=32768, payload_bytes=(1 << 30) - 1))
        time.sleep(0.5)
        after = _vm_kb(pid)  # a server that allocated and waited for the payloads would hold 15 GiB here
        for s in socks:
            rep, _, _ = _read_reply(s)
            assert rep.status == P.Status.TOO_LARGE
            s.close()
        for _ in range(20):
            c.infer(img)
    # resident memory only: each connection thread reserves (untouched) address space for its stack
    # and malloc arena, but a zero-filled 1 GiB payload buffer would be resident
    assert after["VmRSS"] - before["VmRSS"] < 64 * 1024, (before, after)


def test_sigterm_answers_the_request_in_flight_then_stops(model_path, backend):
    proc, addr = _serve_proc(model_path)
    try:
        _memory_stays_bounded(proc.pid, addr)
        idle = socket.create_connection(addr, timeout=10)
        s = socket.create_connection(addr, timeout=10)
        img = np.random.default_rng(5).integers(0, 256, RAW_HW, dtype=np.uint8)
        data = P.encode_request(img, request_id=42)
        s.sendall(data[:100])  # the frame is half-way when the signal comes
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.5)
        s.sendall(data[100:])
        rep, payload, _ = _read_reply(s)
        assert rep.status == P.Status.OK and rep.request_id == 42
        np.testing.assert_array_equal(P.decode_hazard(rep, payload),
                                      _direct(backend, img).astype(np.float16).astype(np.float32))
        assert _closed(s) and _closed(idle)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err[-2000:]
        assert "stopped; 26 answered" in out
        with pytest.raises(OSError):
            socket.create_connection(addr, timeout=2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_serve_refuses_a_model_exported_without_its_encoder(tmp_path):
    out = tmp_path / "features_only.onnx"
    side = export_random(out, with_encoder=False)
    assert side["input"]["name"] == "features"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "launch.py", "serve", "--model", str(out), "--port", "0"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "exported without its encoder" in r.stderr and "--with-encoder" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_jax_backend_answers_as_the_predictor(ci_run):
    from jtrav.inference import Predictor
    from jtrav.serve.backends import JaxBackend
    from jtrav.serve.server import HazardServer
    from input_pipeline.m2020 import open_dataset

    backend = JaxBackend(ci_run["run"])
    srv = HazardServer(backend, port=0)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        img = open_dataset(ci_run["world"]).sols[0].frames[0].load_left()
        assert tuple(backend.input_hw) == img.shape
        with Client(*srv.address, timeout=60) as c:
            got = c.infer(img)
        # the server scales pixels to [0, 1] as the encoder would (protocol.to_unit_float), then calls the model
        ref = Predictor.from_workdir(ci_run["run"])(P.to_unit_float(img))
        np.testing.assert_array_equal(got, ref.astype(np.float16).astype(np.float32))
    finally:
        srv.shutdown()
        t.join(timeout=30)
    assert json.loads(json.dumps(backend.describe()))["backend"] == "jax"


def _c_client(tmp_path):
    import shutil

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    exe = tmp_path / "hazard_client"
    subprocess.run([cc, "-O2", "-std=c99", "-D_POSIX_C_SOURCE=200112L", "-o", str(exe),
                    str(ROOT / "jtrav" / "serve" / "c_client" / "hazard_client.c")], check=True, timeout=120)
    return exe


def test_a_c_client_written_from_the_protocol_doc_gets_the_same_hazard(server, backend, tmp_path):
    exe = _c_client(tmp_path)
    img = np.random.default_rng(11).integers(0, 256, RAW_HW, dtype=np.uint8)
    (tmp_path / "frame.u8").write_bytes(img.tobytes())
    host, port = server.address
    args = [str(exe), host, str(port), str(RAW_HW[1]), str(RAW_HW[0]), str(tmp_path / "frame.u8"),
            str(tmp_path / "hazard.f16")]
    subprocess.run(args, check=True, timeout=60)
    got = np.frombuffer((tmp_path / "hazard.f16").read_bytes(), "<f2").reshape(RAW_HW)
    np.testing.assert_array_equal(got, _direct(backend, img).astype(np.float16))
    args[3] = str(RAW_HW[1] - 1)  # a frame of the wrong size: status 5 and the server's message
    r = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert r.returncode == 3 and "status 5" in r.stderr and "the model takes" in r.stderr


# ------------------------------------------------------------------ protocol v2: the range plane
@pytest.fixture(scope="module")
def geom_backend(tmp_path_factory):
    from jtrav.serve.backends import OnnxBackend

    out = tmp_path_factory.mktemp("serve_geom") / "geom.onnx"
    export_random_geometry(out)
    return OnnxBackend(out, threads=1)


@pytest.fixture(scope="module")
def geom_server(geom_backend):
    yield from _serving(geom_backend)


def _range_and_attitude(seed):
    from jtrav import export
    from jtrav.deploy import frames

    rng = np.random.default_rng(seed)
    q = frames.euler_to_quat(*np.deg2rad(rng.uniform(-6, 6, 2)), float(rng.uniform(-3, 3)))
    return export.random_range(rng, 1, RAW_HW)[0], np.asarray(q, np.float64)


def test_v2_request_with_range_and_attitude_to_a_geometry_model(geom_server, geom_backend):
    rng = np.random.default_rng(21)
    with Client(*geom_server.address, timeout=30) as c:
        for k, dtype in enumerate((np.uint8, np.uint16, np.uint8)):
            img = _image(rng, dtype)
            r, q = _range_and_attitude(k)
            got = c.infer(img, range_HxW=r, quaternion=q)
            ref = geom_backend(P.to_unit_float(img)[None], r[None], np.asarray(q, np.float32)[None])[0]
            np.testing.assert_array_equal(got, ref.astype(np.float16).astype(np.float32))
        # the range and the attitude both reach the model (attitude left out: level)
        level = c.infer(img, range_HxW=r)
        none = c.infer(img, range_HxW=np.full_like(r, np.nan), quaternion=q)
        assert np.abs(level - got).max() > 0 and np.abs(none - got).max() > 1e-3
    # the reply to a v2 request is version 2
    s = _raw(geom_server)
    s.sendall(P.encode_request(img, request_id=5, range_HxW=r, quaternion=q))
    rep, payload, msg = _read_reply(s)
    assert rep.status == P.Status.OK and rep.version == 2 and rep.request_id == 5 and msg == ""
    s.close()


def test_v1_request_to_a_geometry_model_is_answered_needs_range_and_goes_on(geom_server, geom_backend):
    img = _image(np.random.default_rng(2))
    s = _raw(geom_server)
    s.sendall(P.encode_request(img, request_id=31))
    rep, payload, msg = _read_reply(s)
    assert rep.status == P.Status.NEEDS_RANGE == 12 and rep.version == 1 and rep.request_id == 31
    assert payload == b"" and "stereo geometry channels" in msg and "version 2" in msg
    # a v2 request with the attitude but no range plane: the same answer
    s.sendall(P.encode_request(img, request_id=32, quaternion=(1.0, 0, 0, 0)))
    rep, _, msg = _read_reply(s)
    assert rep.status == P.Status.NEEDS_RANGE and rep.version == 2 and "range" in msg
    # the connection goes on: a good v2 frame on it is answered
    r, q = _range_and_attitude(3)
    s.sendall(P.encode_request(img, request_id=33, range_HxW=r, quaternion=q))
    rep, payload, _ = _read_reply(s)
    assert rep.status == P.Status.OK and rep.request_id == 33
    ref = geom_backend(P.to_unit_float(img)[None], r[None], np.asarray(q, np.float32)[None])[0]
    np.testing.assert_array_equal(P.decode_hazard(rep, payload), ref.astype(np.float16).astype(np.float32))
    s.close()
    with Client(*geom_server.address, timeout=30) as c, pytest.raises(ServerError, match="NEEDS_RANGE"):
        c.infer(img)


def _ext(**kw):
    h, w = RAW_HW
    f = dict(range_type=1, attitude=0, reserved=0, range_bytes=4 * w * h, qw=1.0, qx=0.0, qy=0.0, qz=0.0)
    f.update(kw)
    return P.REQUEST_EXT.pack(*f.values())


def test_malformed_v2_requests(geom_server):
    h, w = RAW_HW
    img = _image(np.random.default_rng(4)).tobytes()
    rng_plane = np.full(RAW_HW, 5.0, np.float32).tobytes()
    cases = {  # extension -> status, closes
        "range_bytes_mismatch": (_ext(range_bytes=4 * w * h - 4), rng_plane[:-4], P.Status.BAD_PAYLOAD, True),
        "range_too_large": (_ext(range_bytes=1 << 30), b"", P.Status.TOO_LARGE, True),
        "unknown_range_type": (_ext(range_type=7), rng_plane, P.Status.BAD_RANGE, False),
        "not_a_rotation": (_ext(attitude=1, qw=2.0), rng_plane, P.Status.BAD_RANGE, False),
    }
    for name, (ext, plane, status, closes) in cases.items():
        s = _raw(geom_server)
        s.sendall(_header(version=2) + ext + img + plane)
        rep, _, msg = _read_reply(s)
        assert rep.status == status and rep.version == 2 and msg, (name, rep, msg)
        if closes:
            assert _closed(s), name
        else:
            r, q = _range_and_attitude(1)
            s.sendall(P.encode_request(_image(np.random.default_rng(0)), request_id=9, range_HxW=r, quaternion=q))
            rep2, _, _ = _read_reply(s)
            assert rep2.status == P.Status.OK and rep2.request_id == 9, name
        s.close()


def test_v2_with_range_to_a_plain_model_is_answered_and_v1_replies_stay_v1(server, backend):
    img = _image(np.random.default_rng(6))
    r, q = _range_and_attitude(6)
    s = _raw(server)
    s.sendall(P.encode_request(img, request_id=1))
    rep1, pay1, _ = _read_reply(s)
    assert rep1.status == P.Status.OK and rep1.version == 1
    assert len(P.encode_request(img, request_id=1)) == 24 + img.size   # a v1 request is as it was
    s.sendall(P.encode_request(img, request_id=2, range_HxW=r, quaternion=q))
    rep2, pay2, _ = _read_reply(s)
    assert rep2.status == P.Status.OK and rep2.version == 2 and pay2 == pay1   # the range is read and ignored
    s.close()


def test_v2_request_bytes_are_the_documented_layout():
    img = np.arange(6, dtype=np.uint8).reshape(2, 3)
    rng = np.array([[1.0, 2.0, np.nan], [0.0, 4.5, 8.0]], np.float32)
    data = P.encode_request(img, request_id=0x01020304, range_HxW=rng, quaternion=(1.0, 0.0, 0.0, 0.0))
    head = bytes.fromhex("4a545251" "0200" "01" "01" "04030201" "03000000" "02000000" "06000000")
    ext = bytes.fromhex("01" "01" "0000" "18000000" "0000803f" "00000000" "00000000" "00000000")
    assert data[:48] == head + ext and data[48:54] == bytes(range(6))
    assert data[54:] == rng.astype("<f4").tobytes() and len(data) == 48 + 6 + 24
    doc = (ROOT / "docs" / "protocol.md").read_text()
    assert " ".join(f"{b:02x}" for b in head) in doc and " ".join(f"{b:02x}" for b in ext) in doc
    assert " ".join(f"{b:02x}" for b in data[54:]) in doc


def test_the_c_client_sends_v2_with_a_range_file(geom_server, geom_backend, tmp_path):
    exe = _c_client(tmp_path)
    img = np.random.default_rng(12).integers(0, 256, RAW_HW, dtype=np.uint8)
    r, q = _range_and_attitude(12)
    (tmp_path / "frame.u8").write_bytes(img.tobytes())
    (tmp_path / "range.f32").write_bytes(r.astype("<f4").tobytes())
    host, port = geom_server.address
    base = [str(exe), host, str(port), str(RAW_HW[1]), str(RAW_HW[0]), str(tmp_path / "frame.u8"),
            str(tmp_path / "hazard.f16")]
    qs = [repr(float(v)) for v in np.asarray(q, np.float32)]
    subprocess.run(base + [str(tmp_path / "range.f32"), *qs], check=True, timeout=60)
    got = np.frombuffer((tmp_path / "hazard.f16").read_bytes(), "<f2").reshape(RAW_HW)
    ref = geom_backend(P.to_unit_float(img)[None], r[None], np.asarray(q, np.float32).astype(np.float64)[None])[0]
    np.testing.assert_array_equal(got, ref.astype(np.float16))
    subprocess.run(base + [str(tmp_path / "range.f32")], check=True, timeout=60)   # no attitude: level
    got_level = np.frombuffer((tmp_path / "hazard.f16").read_bytes(), "<f2").reshape(RAW_HW)
    np.testing.assert_array_equal(got_level, geom_backend(P.to_unit_float(img)[None], r[None])[0].astype(np.float16))
    # the v1 path to this model: status 12 and the server's message
    rv1 = subprocess.run(base, capture_output=True, text=True, timeout=60)
    assert rv1.returncode == 3 and "status 12" in rv1.stderr and "stereo range" in rv1.stderr


def test_jax_backend_of_a_geometry_run_takes_v2_and_refuses_v1():
    """The JAX backend of a run on geometry channels (here a random one): a v2 request is answered as
    the Predictor given the range and the attitude; a v1 request gets NEEDS_RANGE."""
    from jtrav.serve.backends import JaxBackend
    from jtrav.serve.server import HazardServer
    from ship_helpers import random_geometry_predictor

    backend = JaxBackend.__new__(JaxBackend)   # a JaxBackend without a workdir: its predictor set directly
    backend.predictor, backend.input_hw, backend.workdir = random_geometry_predictor(), RAW_HW, "random"
    backend.needs_range = backend.predictor.needs_range
    srv = HazardServer(backend, port=0)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        img = _image(np.random.default_rng(8))
        r, q = _range_and_attitude(8)
        with Client(*srv.address, timeout=60) as c:
            got = c.infer(img, range_HxW=r, quaternion=q)
            with pytest.raises(ServerError, match="NEEDS_RANGE.*version 2") as e:
                c.infer(img)
            assert e.value.status == 12
        ref = backend.predictor(P.to_unit_float(img), r, quaternion=np.asarray(q, np.float32).astype(np.float64))
        np.testing.assert_array_equal(got, ref.astype(np.float16).astype(np.float32))
        assert backend.describe()["needs_range"] is True
    finally:
        srv.shutdown()
        t.join(timeout=30)
