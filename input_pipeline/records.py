"""The stored example: TFDS feature spec, ArrayRecord shard writing, metadata, fast record parsing.

The dataset is a plain TFDS folder (`dataset_info.json`, `features.json`, `metadata.json`,
`jtrav_features-{split}.array_record-XXXXX-of-YYYYY`) readable with
`tfds.builder_from_directory(dir).as_data_source(split)`, with no TensorFlow installed: examples
are serialised by the TFDS `FeaturesDict` (tf.Example protos built by TFDS's bundled protobuf
classes), shards are written with `array_record` directly, and `tfds.folder_dataset.write_metadata`
records the splits. Every array is stored with `Encoding.BYTES`, so the float16 patch features
stay 16-bit on disk and decode with `np.frombuffer` (no upcast, no copy).
"""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import tensorflow_datasets as tfds
import xxhash

from input_pipeline import shard_reader
from input_pipeline.shard_reader import uvarint as _varint
from jtrav.errors import DataError, read_json

DATASET_NAME = "jtrav_features"
VERSION = "1.0.0"
# uncompressed: float16 patch tokens do not compress, and decompression would cap read speed.
WRITER_OPTIONS = "group_size:1,uncompressed"

_B = tfds.features.Encoding.BYTES
# name -> (row shape after the leading variable axis or None for fixed, dtype)
ROW_FIELDS = {
    "track_uv": ((2,), np.float32), "track_slip": ((), np.float32), "track_seg": ((), np.int32),
    "seg_psd": (("F",), np.float32), "seg_slip": ((), np.float32),
    "neg_uv": ((2,), np.float32), "mask_uv": ((2,), np.float32),
    "dense_uv": ((2,), np.float32), "dense_slip": ((), np.float32),
    "track_ref": (("R",), np.float32), "neg_ref": (("R",), np.float32), "seg_true_slip": ((), np.float32),
}
SCALAR_FIELDS = ("sol_index", "frame_index")
# Columns of `track_ref` / `neg_ref` (one row per `track_uv` / `neg_uv` row; docs/examples.md):
# stereo range at the pixel (m, NaN where stereo is invalid), brightness (the left image scaled to
# [0, 1] by its bit depth, 5 x 5 mean), contrast (9 x 9 local standard deviation of that image) and
# the truth terrain class at the pixel's ground point (-1 without truth), and, at track pixels of
# synthetic sols, the noise-free slip the rover would feel standing on the pixel's ground point heading
# from its position at the image (`jtrav.sim.slip.vehicle_slip_toward`, the dense truth's function)
# with the body pitch of that pose (deg, + = uphill); NaN without truth and at rock pixels. Datasets
# made before the last two existed have 4 columns (metadata.json `ref_columns` says which).
# For evaluation only.
REF_COLUMNS = ("range_m", "brightness", "contrast", "truth_class", "pixel_slip", "pixel_pitch_deg")


def example_features(*, grid: tuple[int, int], dim: int, num_freq: int,
                     num_ref: int = len(REF_COLUMNS)) -> tfds.features.FeaturesDict:
    """The TFDS spec of one example (one left image); see docs/examples.md."""
    spec = {
        "feats": tfds.features.Tensor(shape=(*grid, dim), dtype=np.float16, encoding=_B),
        "image_hw": tfds.features.Tensor(shape=(2,), dtype=np.int32, encoding=_B),
        "sol_index": tfds.features.Tensor(shape=(), dtype=np.int32),
        "frame_index": tfds.features.Tensor(shape=(), dtype=np.int32),
    }
    for name, (row, dtype) in ROW_FIELDS.items():
        row = tuple(num_freq if r == "F" else num_ref if r == "R" else r for r in row)
        spec[name] = tfds.features.Tensor(shape=(None, *row), dtype=dtype, encoding=_B)
    return tfds.features.FeaturesDict(spec)


class Serializer:
    """TFDS's tf.Example encoding of `features`, with map keys in sorted order (deterministic=True),
    so equal examples give equal bytes whichever process writes them."""

    def __init__(self, features: tfds.features.FeaturesDict):
        from tensorflow_datasets.core import example_serializer

        self.features = features
        self._ser = example_serializer.ExampleSerializer(features.get_serialized_info())

    def __call__(self, example: dict) -> bytes:
        proto = self._ser.get_tf_example(self.features.encode_example(example))
        return proto.SerializeToString(deterministic=True)


def shard_name(split: str, index: int, count: int) -> str:
    return f"{DATASET_NAME}-{split}.array_record-{index:05d}-of-{count:05d}"


def write_records(path: pathlib.Path, records) -> tuple[int, int]:
    """Stream serialised examples into one ArrayRecord file, atomically (tmp name, then rename),
    with its digest file beside it (`shard_reader.digest_path`: two XXH3 hashes per record, written
    before the shard is renamed into place, so a finished shard always has its digest).

    Returns (records, bytes). On an error the partial file is removed and nothing is renamed.
    """
    from array_record.python import array_record_module

    tmp = path.with_name(path.name + ".tmp")
    writer = array_record_module.ArrayRecordWriter(os.fspath(tmp), WRITER_OPTIONS)
    n = nbytes = 0
    crcs = []
    try:
        for rec in records:
            writer.write(rec)
            crcs.append(shard_reader.record_digest(rec))
            n, nbytes = n + 1, nbytes + len(rec)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    writer.close()
    shard_reader.write_digest(path, crcs, structure=shard_reader.structure_digest(tmp, n))
    os.replace(tmp, path)
    return n, nbytes


def write_shard(out: pathlib.Path, features, split: str, index: int, count: int, examples) -> tuple[str, int, int]:
    """Serialise `examples` (dicts) into shard `index` of `count` of `split`; (name, n, bytes)."""
    name = shard_name(split, index, count)
    ser = Serializer(features)
    n, nbytes = write_records(pathlib.Path(out) / name, (ser(ex) for ex in examples))
    return name, n, nbytes


def write_metadata(out: pathlib.Path, *, features, split_shards: dict[str, list[tuple[str, int, int]]],
                   metadata: dict, description: str) -> None:
    """Write the TFDS metadata; `split_shards[split]` = [(file name, num examples, num bytes)]."""
    split_infos = [tfds.core.SplitInfo(name=split, shard_lengths=[n for _, n, _ in shards],
                                       num_bytes=sum(b for _, _, b in shards))
                   for split, shards in split_shards.items() if shards]
    if not split_infos:
        raise ValueError(f"{out}: no examples were written, nothing to describe")
    tfds.folder_dataset.write_metadata(
        data_dir=os.fspath(out), features=features, split_infos=split_infos, version=VERSION,
        check_data=False,  # its check reads through tf.data
        description=description, metadata=tfds.core.MetadataDict(metadata))
    _write_metadata_digest(pathlib.Path(out))


# TFDS's own files; metadata.json (ours, read by jtrav.data.Source) is checked field by field
METADATA_FILES = ("dataset_info.json", "features.json")
METADATA_DIGEST = "metadata_digest.json"


def _file_hash(path: pathlib.Path) -> str:
    return xxhash.xxh3_64_hexdigest(path.read_bytes())


def _write_metadata_digest(out: pathlib.Path) -> None:
    """XXH3 of each TFDS metadata file, written last (atomically): text edits that stay valid JSON
    (a flipped bit can turn '.{' into a valid 'ф') are caught only by a digest."""
    doc = {name: _file_hash(out / name) for name in METADATA_FILES if (out / name).is_file()}
    tmp = out / (METADATA_DIGEST + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, out / METADATA_DIGEST)


def check_metadata_digest(data_dir) -> None:
    """DataError naming the first metadata file that differs from `metadata_digest.json` (a dataset
    written before the digest existed has none: nothing to check)."""
    data_dir = pathlib.Path(data_dir)
    digest = data_dir / METADATA_DIGEST
    if not digest.is_file():
        return
    doc = read_json(digest, "metadata digest")
    if not isinstance(doc, dict):
        raise DataError(f"{digest}: expected a JSON object, got {type(doc).__name__}")
    for name, want in sorted(doc.items()):
        path = data_dir / name
        if path.is_file() and _file_hash(path) != want:
            raise DataError(f"{path}: does not match {digest} (the file is damaged or was edited); "
                            "make the features again")


def _builder(data_dir: pathlib.Path):
    """The TFDS builder of a features folder; damaged TFDS metadata is a DataError naming the folder's files."""
    check_metadata_digest(data_dir)
    for name in ("dataset_info.json", "features.json"):  # read first: TFDS's own errors name no file
        doc = read_json(data_dir / name, "TFDS metadata")
        if not isinstance(doc, dict):
            raise DataError(f"{data_dir / name}: expected a JSON object, got {type(doc).__name__}")
    try:
        return tfds.builder_from_directory(os.fspath(data_dir))
    except Exception as e:  # valid JSON that TFDS cannot use (a missing or mistyped field)
        msg = " ".join(str(e).split())[:300]
        raise DataError(f"{data_dir / 'dataset_info.json'} or {data_dir / 'features.json'}: TFDS metadata "
                        f"does not describe a dataset ({type(e).__name__}: {msg})") from e


def open_split(data_dir, split: str, *, raw: bool = True):
    """(`tfds` data source of a split, dataset info); raw=True gives serialised bytes per record."""
    data_dir = pathlib.Path(data_dir)
    if not (data_dir / "dataset_info.json").is_file():
        raise FileNotFoundError(f"{data_dir}: not a features dataset (no dataset_info.json); "
                                "make one with `python launch.py features`")
    builder = _builder(data_dir)
    if split not in builder.info.splits:
        raise ValueError(f"{data_dir}: no split {split!r} (has {sorted(builder.info.splits)})")
    method = tfds.decode.DeserializeMethod.RAW_BYTES if raw else tfds.decode.DeserializeMethod.DESERIALIZE_AND_DECODE
    return builder.as_data_source(split, deserialize_method=method), builder.info


def shard_paths(data_dir, info, split: str) -> tuple[list[str], np.ndarray]:
    """Shard file paths of a split and the cumulative example counts that end each shard."""
    si = info.splits[split]
    names = [shard_name(split, i, si.num_shards) for i in range(si.num_shards)]
    return [os.fspath(pathlib.Path(data_dir) / n) for n in names], np.cumsum(si.shard_lengths)


# --- fast parsing of the serialised tf.Example (zero-copy views of the BYTES fields) ---------------
# Wire format (tensorflow/core/example/{example,feature}.proto): Example{1: Features{1: map entry
# {1: key, 2: Feature{1: BytesList{1: bytes}, 2: FloatList{1: packed f32}, 3: Int64List{1: packed}}}}}.


def _fields(buf, lo: int, hi: int):
    """Yield (field number, wire type, value or (start, end)) of one message's fields."""
    i = lo
    while i < hi:
        tag, i = _varint(buf, i)
        num, wt = tag >> 3, tag & 7
        if wt == 2:
            n, i = _varint(buf, i)
            yield num, wt, (i, i + n)
            i += n
        elif wt == 0:
            v, i = _varint(buf, i)
            yield num, wt, v
        elif wt == 5:
            yield num, wt, (i, i + 4)
            i += 4
        elif wt == 1:
            yield num, wt, (i, i + 8)
            i += 8
        else:
            raise ValueError(f"unsupported protobuf wire type {wt}")


def parse_raw(record: bytes) -> dict[str, memoryview | list[int]]:
    """Serialised tf.Example -> {key: memoryview of its single bytes value | list of int64s}."""
    buf = memoryview(record)
    out = {}
    for num, _, (flo, fhi) in _fields(buf, 0, len(buf)):
        if num != 1:
            continue
        for _, _, (elo, ehi) in _fields(buf, flo, fhi):
            key, val = None, None
            for enum_, _, span in _fields(buf, elo, ehi):
                if enum_ == 1:
                    key = bytes(buf[span[0]:span[1]]).decode()
                elif enum_ == 2:
                    val = span
            if key is None or val is None:
                continue
            for kind, _, (klo, khi) in _fields(buf, *val):
                if kind == 1:  # BytesList
                    vals = [buf[s:e] for n, _, (s, e) in _fields(buf, klo, khi) if n == 1]
                    out[key] = vals[0] if len(vals) == 1 else vals
                elif kind == 3:  # Int64List, packed or not
                    ints = []
                    for _, wt, v in _fields(buf, klo, khi):
                        if wt == 0:
                            ints.append(v)
                        else:
                            j = v[0]
                            while j < v[1]:
                                x, j = _varint(buf, j)
                                ints.append(x)
                    out[key] = [x - (1 << 64) if x >= 1 << 63 else x for x in ints]
    return out


def decode_fast(record: bytes, features: tfds.features.FeaturesDict) -> dict[str, np.ndarray]:
    """Decode a record as TFDS would, but BYTES tensors come back as views of `record`."""
    raw = parse_raw(record)
    out = {}
    for name, feat in features.items():
        if name not in raw:
            raise ValueError(f"record has no field {name!r}")
        v = raw[name]
        if isinstance(v, memoryview):
            shape = tuple(-1 if d is None else d for d in feat.shape)
            out[name] = np.frombuffer(v, dtype=feat.np_dtype).reshape(shape)
        else:
            out[name] = np.asarray(v, dtype=feat.np_dtype).reshape(feat.shape)
    return out
