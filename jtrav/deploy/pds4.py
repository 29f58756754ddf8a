"""Small readers for the geometry parts of Mars 2020 PDS4 labels (standard library XML only).

Element names follow the PDS4 geometry (geom) and imaging (img) local data dictionaries, as
written in the NavCam label `tests/fixtures/pds4/NLF_0629_...xml`:
- `geom:Camera_Model_Parameters/geom:CAHVORE_Model` (or `CAHVOR_Model`, `CAHV_Model`) holds the
  vectors `Vector_Center` (C), `Vector_Axis` (A), `Vector_Horizontal` (H), `Vector_Vertical` (V),
  `Vector_Optical` (O), `Radial_Terms` (R), `Entrance_Terms` (E) and `cahvore_model_type`,
  `cahvore_model_parameter`; its `Coordinate_Space_Reference` names the frame of the vectors.
- `geom:Coordinate_Space_Definition` gives each frame's `Vector_Origin_Offset` and
  `Quaternion_Plus_Direction` (qcos, qsin1..3) relative to the frame its
  `Coordinate_Space_Reference` points to.
- `img:Imaging/img:Subframe` and `img:Downsampling` give the image size.
"""

from __future__ import annotations

import pathlib
import xml.etree.ElementTree as ET

NS = {
    "pds": "http://pds.nasa.gov/pds4/pds/v1",
    "geom": "http://pds.nasa.gov/pds4/geom/v1",
    "img": "http://pds.nasa.gov/pds4/img/v1",
}
_MODEL_TAGS = ("CAHVORE", "CAHVOR", "CAHV")
_VECTORS = {  # model letter -> (element, its three component tags)
    "C": ("Vector_Center", ("x_position", "y_position", "z_position")),
    "A": ("Vector_Axis", ("x_unit", "y_unit", "z_unit")),
    "H": ("Vector_Horizontal", ("x_pixel", "y_pixel", "z_pixel")),
    "V": ("Vector_Vertical", ("x_pixel", "y_pixel", "z_pixel")),
    "O": ("Vector_Optical", ("x_unit", "y_unit", "z_unit")),
    "R": ("Radial_Terms", ("c0", "c1", "c2")),
    "E": ("Entrance_Terms", ("c0", "c1", "c2")),
}


def parse(path) -> tuple[ET.Element, str]:
    path = pathlib.Path(path)
    try:
        return ET.parse(path).getroot(), str(path)
    except (OSError, ET.ParseError) as err:
        raise ValueError(f"{path}: cannot read PDS4 label: {err}") from err


def _text(elem: ET.Element, tag: str, where: str) -> str:
    child = elem.find(tag, NS)
    if child is None or child.text is None or not child.text.strip():
        raise ValueError(f"{where}: missing <{tag}>")
    return child.text.strip()


def _float(elem: ET.Element, tag: str, where: str) -> float:
    text = _text(elem, tag, where)
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{where}: <{tag}> is not a number: {text!r}") from None


def _frame_of(reference: ET.Element | None) -> str | None:
    """Frame named by a geom:Coordinate_Space_Reference (indexed frame type or internal reference)."""
    if reference is None:
        return None
    kind = reference.find("geom:Coordinate_Space_Indexed/geom:coordinate_space_frame_type", NS)
    if kind is not None and kind.text:
        return kind.text.strip()
    ref = reference.find("pds:Local_Internal_Reference/pds:local_identifier_reference", NS)
    return ref.text.strip() if ref is not None and ref.text else None


def camera_model_fields(path) -> dict:
    """The label's camera model as a `CameraModel.from_dict` dictionary (with `frame`, `width`, `height`)."""
    root, name = parse(path)
    params = root.find(".//geom:Camera_Model_Parameters", NS)
    if params is None:
        raise ValueError(f"{name}: no <geom:Camera_Model_Parameters>")
    for kind in _MODEL_TAGS:
        model = params.find(f"geom:{kind}_Model", NS)
        if model is not None:
            break
    else:
        raise ValueError(f"{name}: <geom:Camera_Model_Parameters> has no CAHVORE/CAHVOR/CAHV model")
    where = f"{name}: <geom:{kind}_Model>"
    d: dict = {"type": kind}
    for letter in kind:
        elem_name, comps = _VECTORS[letter]
        elem = model.find(f"geom:{elem_name}", NS)
        if elem is None:
            raise ValueError(f"{where}: missing <geom:{elem_name}> ({letter})")
        d[letter] = [_float(elem, f"geom:{c}", f"{where}/{elem_name}") for c in comps]
    if kind == "CAHVORE":
        text = _text(model, "geom:cahvore_model_type", where)
        try:
            d["mtype"] = int(text)
        except ValueError:
            raise ValueError(f"{where}: <geom:cahvore_model_type> is not an integer: {text!r}") from None
        d["mparm"] = _float(model, "geom:cahvore_model_parameter", where)
    d["frame"] = _frame_of(params.find("geom:Coordinate_Space_Reference", NS))
    d.update(image_size(root, name))
    return d


def image_size(root: ET.Element, name: str) -> dict:
    """{'width', 'height'} of the delivered image: the subframe over the pixel averaging."""
    sub = root.find(".//img:Imaging/img:Subframe", NS)
    if sub is None:
        return {}
    where = f"{name}: <img:Subframe>"
    lines, samples = int(_float(sub, "img:lines", where)), int(_float(sub, "img:samples", where))
    avg = root.find(".//img:Imaging/img:Downsampling/img:Pixel_Averaging_Dimensions", NS)
    if avg is not None:
        lines //= int(_float(avg, "img:height_pixels", f"{name}: <img:Pixel_Averaging_Dimensions>"))
        samples //= int(_float(avg, "img:width_pixels", f"{name}: <img:Pixel_Averaging_Dimensions>"))
    # The data array's own axes are authoritative; disagreeing sizes mean a label we misread.
    for arr in root.iter():
        if not arr.tag.endswith(("Array_2D_Image", "Array_3D_Image")):
            continue
        axes = {a.findtext("pds:axis_name", namespaces=NS): a.findtext("pds:elements", namespaces=NS)
                for a in arr.findall("pds:Axis_Array", NS)}
        if "Line" in axes and "Sample" in axes and (int(axes["Line"]), int(axes["Sample"])) != (lines, samples):
            raise ValueError(f"{name}: img:Subframe gives {samples} x {lines} but the image array is "
                             f"{axes['Sample']} x {axes['Line']} (samples x lines)")
        break
    return {"width": samples, "height": lines}


def frame_definitions(path) -> list[dict]:
    """Every geom:Coordinate_Space_Definition: ids, frame type, offset, quaternion, reference frame."""
    root, name = parse(path)
    out = []
    for cs in root.iter(f"{{{NS['geom']}}}Coordinate_Space_Definition"):
        ids = [e.text.strip() for e in cs.findall("pds:local_identifier", NS) if e.text]
        where = f"{name}: <geom:Coordinate_Space_Definition> {ids[0] if ids else '?'}"
        off = cs.find("geom:Vector_Origin_Offset", NS)
        quat = cs.find("geom:Quaternion_Plus_Direction", NS)
        kind = cs.find("geom:Coordinate_Space_Present/geom:Coordinate_Space_Indexed/"
                       "geom:coordinate_space_frame_type", NS)
        out.append({
            "ids": ids,
            "frame_type": kind.text.strip() if kind is not None and kind.text else None,
            "offset": None if off is None else
            [_float(off, f"geom:{c}", where) for c in ("x_position", "y_position", "z_position")],
            "quaternion": None if quat is None else
            [_float(quat, f"geom:{c}", where) for c in ("qcos", "qsin1", "qsin2", "qsin3")],
            "rotation_direction": None if quat is None else quat.findtext("geom:rotation_direction",
                                                                          namespaces=NS),
            "reference": _frame_of(cs.find("geom:Coordinate_Space_Reference", NS)),
            "where": where,
        })
    return out
