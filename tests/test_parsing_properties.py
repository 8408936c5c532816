"""Property-based tests: random calib.json and manifest.json contents never give a traceback.

The property, for `read_calib(path)` and `read_manifest(model_dir)`: the parser either returns a valid
object or raises the project's UserError subclass (SceneFormatError / ModelDirError) whose message is
one line starting with the file's path; never KeyError, TypeError, OverflowError, RecursionError, a
bare ValueError, or a numpy RuntimeWarning. Inputs: random JSON values, non-JSON and non-UTF-8 bytes,
NaN/Infinity literals (Python's json reads them), huge numbers, nested lists of wrong shapes, wrong
types for every field, missing and extra keys, and valid documents with one to three fields mutated.

Every bug these found has a plain regression test with its minimal example.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gaussianbev.runtime.engine.manifest import (
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    Manifest,
    ModelDirError,
    rasterizer_constants,
    read_manifest,
    sha256_file,
)
from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIR
from gaussianbev.runtime.engine.rig import RigInput
from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry.bev_grid import CLASSES
from gaussianbev.runtime.scene import scene_format
from gaussianbev.runtime.scene.scene_format import (
    FORMAT_TAG,
    MAX_IMAGE_SIDE,
    Calib,
    SceneFormatError,
    parse_calib,
    read_calib,
)

# Sized so the whole file runs in well under a minute on a shared 2-core machine; GBEV_PROPERTY_SCALE=20
# runs twenty times the examples (a longer search, e.g. after editing a parser).
SCALE = float(os.environ.get("GBEV_PROPERTY_SCALE", "1"))
PROPERTY = settings(
    max_examples=max(1, round(150 * SCALE)),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
FEW = settings(PROPERTY, max_examples=max(1, round(60 * SCALE)))

DEFAULT_MODEL = DEFAULT_MODEL_DIR
SHIPPED_MANIFEST = json.loads((DEFAULT_MODEL / MANIFEST_NAME).read_text())
GRAPH_FILES = ("generator.onnx", "head.onnx")

# --- random JSON -------------------------------------------------------------------------------------

FIELD_NAMES = sorted(
    {"format", "ego_frame", "pixel_convention", "bev_grid", "cameras", "meta", "name", "width", "height", "K",
     "translation", "rotation", "x_min", "x_max", "y_min", "y_max", "resolution"}
    | set(SHIPPED_MANIFEST) | set(SHIPPED_MANIFEST["input"]) | set(SHIPPED_MANIFEST["rasterizer"])
    | {"file", "inputs", "outputs", "generator", "head"}
)
HUGE_INTS = st.sampled_from([2**63, -(2**64), 10**308, 10**309, -(10**400), 2**1024, 10**4000])
NUMBERS = (
    st.integers()
    | HUGE_INTS
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.sampled_from([0, -0.0, 5e-324, 1e-320, 1e308, -1e308, float("nan"), float("inf"), float("-inf")])
)
ODD_STRINGS = st.sampled_from(
    ["", "1", "1.0", "-1e999", "nan", "inf", "0x10", "CAM\n", "CAM_0", "a/b", "..", ".", "\x00", "\u2028", "é",
     "manifest.json", "generator.onnx", FORMAT_TAG, MANIFEST_FORMAT]
)
LEAVES = st.none() | st.booleans() | NUMBERS | st.text(max_size=8) | ODD_STRINGS
KEYS = st.text(max_size=6) | st.sampled_from(FIELD_NAMES + ["", "a\nb", "K ", "Width", "\u2028"])
JSON = st.recursive(
    LEAVES, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(KEYS, inner, max_size=4), max_leaves=12
)
# Nested lists of numbers of random (mostly wrong) shapes, for K / translation / rotation / feature_hw.
NUMBER_NESTS = st.recursive(NUMBERS, lambda inner: st.lists(inner, max_size=5), max_leaves=16)
VALUES = JSON | NUMBER_NESTS


@st.composite
def mutated(draw, base) -> object:
    """`base` with one to three locations replaced by random values, deleted, or given an extra key/item."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        # Walk down from the root, stopping a third of the time at each level: every top-level field is
        # as likely as any other, however large the free-form subtrees (a manifest's parity, model_card).
        parent, key, target = None, None, doc
        while isinstance(target, (dict, list)) and target and draw(st.integers(0, 2)):
            step = draw(st.sampled_from(list(target) if isinstance(target, dict) else range(len(target))))
            parent, key, target = target, step, target[step]
        op = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if op == "add" and isinstance(target, (dict, list)):
            if isinstance(target, dict):
                target[draw(KEYS)] = draw(VALUES)
            else:
                target.insert(draw(st.integers(0, len(target))), draw(VALUES))
        elif op == "delete" and parent is not None:
            del parent[key]
        elif parent is None:
            doc = draw(VALUES)
        else:
            parent[key] = draw(VALUES)
    return doc


def _dump(doc) -> bytes:
    return json.dumps(doc).encode()  # allow_nan: writes the NaN / Infinity / -Infinity literals


def _check_user_error(e: BaseException, prefix: Path) -> None:
    """A UserError whose message is one line starting with `prefix` (the file, or the model dir)."""
    assert isinstance(e, UserError), repr(e)
    msg = str(e)
    assert msg.startswith(str(prefix)), msg
    assert len(msg.splitlines()) == 1, msg


# --- calib.json ----------------------------------------------------------------------------------------

CAMERA_NAME = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,12}", fullmatch=True)


@st.composite
def valid_calib_docs(draw) -> dict:
    """A calib.json document the format accepts (optional keys drawn in or out)."""
    names = draw(st.lists(CAMERA_NAME, min_size=1, max_size=3, unique=True))
    cams = []
    for name in names:
        w, h = draw(st.integers(1, 4000)), draw(st.integers(1, 4000))
        fx, fy = draw(st.floats(1.0, 1e4)), draw(st.floats(1.0, 1e4))
        cx, cy, skew = draw(st.floats(-1e4, 1e4)), draw(st.floats(-1e4, 1e4)), draw(st.floats(-5.0, 5.0))
        q = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)))
        if np.linalg.norm(q) < 0.1:
            q = np.array([1.0, 0.0, 0.0, 0.0])
        cams.append({
            "name": name, "width": w, "height": h,
            "K": [[fx, skew, cx], [0, fy, cy], [0, 0, 1]],
            "translation": draw(st.lists(st.floats(-100.0, 100.0) | st.integers(-100, 100), min_size=3, max_size=3)),
            "rotation": (q / np.linalg.norm(q)).tolist(),
        })
    doc = {"cameras": cams}
    if draw(st.booleans()):
        doc.update(format=FORMAT_TAG, ego_frame=scene_format.EGO_FRAME, pixel_convention=scene_format.PIXEL_CONVENTION)
    if draw(st.booleans()):
        res = draw(st.sampled_from([0.25, 0.5, 1, 2]))
        x_min, y_min = draw(st.integers(-100, 10)), draw(st.integers(-100, 10))
        doc["bev_grid"] = {"x_min": x_min, "x_max": x_min + res * draw(st.integers(1, 400)),
                           "y_min": y_min, "y_max": y_min + res * draw(st.integers(1, 400)), "resolution": res}
    if draw(st.booleans()):
        doc["meta"] = draw(st.dictionaries(KEYS, JSON, max_size=3))
    return doc


def _check_valid_calib(calib: Calib, path: Path) -> None:
    """What every caller of read_calib relies on."""
    assert isinstance(calib, Calib) and isinstance(calib.cameras, list) and calib.cameras
    assert len(set(calib.names)) == len(calib.names)
    for cam in calib.cameras:
        assert isinstance(cam.name, str) and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", cam.name), cam.name
        assert all(type(v) is int and 1 <= v <= MAX_IMAGE_SIDE for v in (cam.width, cam.height))
        for arr, shape in ((cam.K, (3, 3)), (cam.translation, (3,)), (cam.rotation, (4,))):
            assert isinstance(arr, np.ndarray) and arr.dtype == np.float64 and arr.shape == shape
            assert np.isfinite(arr).all()
        assert cam.K[0, 0] > 0 and cam.K[1, 1] > 0 and np.allclose(cam.K[2], [0, 0, 1])
        assert abs(np.linalg.norm(cam.rotation) - 1) < 1e-9
    grid = calib.bev_grid
    if grid is not None:
        values = grid.as_array()
        assert np.isfinite(values).all() and all(type(getattr(grid, k)) is float for k in grid.to_dict())
        assert grid.height >= 1 and grid.width >= 1
    assert isinstance(calib.meta, dict)
    # What the runtime computes once per calibration, in float32 without a warning: K and the translations
    # are bounded to what the geometry can mean.
    assert np.abs(calib.intrinsics()).max() <= scene_format.MAX_PIXELS
    assert np.abs(np.stack([c.translation for c in calib.cameras])).max() <= scene_format.MAX_TRANSLATION_M
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rig = RigInput.build(calib, (112, 240))
    assert np.isfinite(rig.k).all() and np.isfinite(rig.cam2ego).all()
    # The parsed calibration round trips (meta aside: it is free-form and may nest deeply).
    again = parse_calib(json.loads(json.dumps({**calib.to_dict(), "meta": {}})), path)
    assert again.names == calib.names and again.bev_grid == calib.bev_grid
    for a, b in zip(again.cameras, calib.cameras):
        assert (a.width, a.height) == (b.width, b.height)
        np.testing.assert_allclose(a.K, b.K, rtol=1e-12)
        np.testing.assert_allclose(a.translation, b.translation, rtol=1e-12)
        np.testing.assert_allclose(a.rotation, b.rotation, rtol=1e-12, atol=1e-15)


def _calib_outcome(path: Path, data: bytes) -> Calib | None:
    """Write `data` to `path` and read it: a valid Calib, or None after a well-formed SceneFormatError."""
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy overflow warning is a traceback-to-be too
        try:
            calib = read_calib(path)
        except SceneFormatError as e:
            _check_user_error(e, path)
            return None
    _check_valid_calib(calib, path)
    return calib


@PROPERTY
@given(doc=valid_calib_docs())
def test_valid_calibrations_are_accepted(tmp_path, doc):
    calib = _calib_outcome(tmp_path / "calib.json", _dump(doc))
    assert calib is not None
    assert calib.names == [c["name"] for c in doc["cameras"]]
    for cam, d in zip(calib.cameras, doc["cameras"]):
        np.testing.assert_array_equal(cam.K, np.array(d["K"], dtype=float))
        np.testing.assert_array_equal(cam.translation, np.array(d["translation"], dtype=float))


@PROPERTY
@given(doc=valid_calib_docs().flatmap(mutated))
@example(doc={"cameras": [{"name": "CAM", "width": 4, "height": 3, "K": [[10**400, 0, 0], [0, 1, 0], [0, 0, 1]],
                           "translation": [0, 0, 0], "rotation": [1, 0, 0, 0]}]})
def test_mutated_calibrations(tmp_path, doc):
    _calib_outcome(tmp_path / "calib.json", _dump(doc))


@PROPERTY
@given(doc=JSON)
def test_random_json_documents(tmp_path, doc):
    _calib_outcome(tmp_path / "calib.json", _dump(doc))


FIELD_PATHS = (
    [("cameras", 0, f) for f in sorted(scene_format._CAM_KEYS)]
    + [("cameras", 0, "K", 0, 0), ("cameras", 0, "K", 1, 2), ("cameras", 0, "K", 2, 2), ("cameras", 0, "K", 1),
       ("cameras", 0, "translation", 2), ("cameras", 0, "rotation", 0)]
    + [("bev_grid", f) for f in sorted(scene_format._GRID_KEYS)]
    + [(f,) for f in sorted(scene_format._TOP_KEYS)]
)
EXTREMES = st.sampled_from(
    [10**400, -(10**400), 10**309, float("inf"), float("-inf"), float("nan"), 1e308, -1e308, 5e-324, 0, -1,
     2**31, MAX_IMAGE_SIDE + 1, True, "1", None, [], {}, [[]], [1, 2], [[1, 0, 0], [0, 1, 0]]]
)


@pytest.mark.parametrize("where", FIELD_PATHS, ids=lambda w: ".".join(map(str, w)))
@settings(PROPERTY, max_examples=max(1, round(25 * SCALE)))
@given(doc=valid_calib_docs(), value=EXTREMES | NUMBERS | VALUES)
def test_every_field_with_a_random_value(tmp_path, where, doc, value):
    """Each field (and some matrix entries) in turn: wrong types and shapes, huge and non-finite numbers."""
    doc.setdefault("bev_grid", {"x_min": -1, "x_max": 1, "y_min": -1, "y_max": 1, "resolution": 0.5})
    target = doc
    for step in where[:-1]:
        target = target[step]
    target[where[-1]] = value
    _calib_outcome(tmp_path / "calib.json", _dump(doc))


NUMBER_TOKEN = re.compile(r"-?\d+(\.\d+)?([eE][-+]?\d+)?")
LITERALS = st.sampled_from(
    ["1" * 5000, "-" + "9" * 4400, "1" * 400, "1e999", "-1e999", "1e-999", "NaN", "Infinity", "-Infinity",
     "-0", "0.0", "true", "null", '"1"', "[]", "{}", "[[[[1]]]]", "1" + "0" * 308, "2e308"]
)


@PROPERTY
@given(doc=valid_calib_docs(), data=st.data())
def test_number_literals_replaced_in_the_text(tmp_path, doc, data):
    """A number of a valid file's text replaced by an extreme literal (4300+ digit ints, 1e999, NaN...)."""
    text = json.dumps(doc)
    spans = [m.span() for m in NUMBER_TOKEN.finditer(text)]
    for _ in range(data.draw(st.integers(1, 3))):
        a, b = data.draw(st.sampled_from(spans))
        text = text[:a] + data.draw(LITERALS) + text[b:]
        spans = [m.span() for m in NUMBER_TOKEN.finditer(text)] or [(0, 0)]
    _calib_outcome(tmp_path / "calib.json", text.encode())


@PROPERTY
@given(doc=valid_calib_docs(), data=st.data())
def test_damaged_bytes(tmp_path, doc, data):
    """Truncated, spliced, non-UTF-8 and re-encoded (UTF-16, BOM) versions of a valid file."""
    raw = _dump(doc)
    how = data.draw(st.sampled_from(["truncate", "splice", "utf16", "bom", "latin1", "random"]))
    if how == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    elif how == "splice":
        at = data.draw(st.integers(0, len(raw)))
        raw = raw[:at] + data.draw(st.binary(min_size=1, max_size=8)) + raw[at:]
    elif how == "utf16":
        raw = raw.decode().encode("utf-16")
    elif how == "bom":
        raw = b"\xef\xbb\xbf" + raw
    elif how == "latin1":
        raw = raw.replace(b'"', b'"\xe9', 1)
    else:
        raw = data.draw(st.binary(max_size=64))
    _calib_outcome(tmp_path / "calib.json", raw)


@FEW
@given(depth=st.integers(1, 3000) | st.sampled_from([990, 1000, 5000, 100_000]),
       where=st.sampled_from(["top", "K", "name", "width", "meta", "format", "bev_grid"]))
def test_deeply_nested_lists(tmp_path, depth, where):
    """Nesting beyond the recursion limit makes Python's json raise RecursionError."""
    nest = "[" * depth + "]" * depth
    base = ('{"cameras": [{"name": "CAM", "width": 4, "height": 3, "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], '
            '"translation": [0, 0, 0], "rotation": [1, 0, 0, 0]}]}')
    if where == "top":
        text = nest
    elif where in ("meta", "format", "bev_grid"):
        text = base[:-1] + f', "{where}": {nest}}}'
    else:
        text = re.sub(rf'"{where}": ("[^"]*"|\[\[.*?\]\]|\d+)', f'"{where}": {nest}', base, count=1)
    _calib_outcome(tmp_path / "calib.json", text.encode())


# Regression tests: the minimal examples the properties above found (each was a traceback or a wrong
# acceptance before this change).

def _one_camera(**fields) -> dict:
    cam = {"name": "CAM", "width": 4, "height": 3, "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
           "translation": [0, 0, 0], "rotation": [1, 0, 0, 0]}
    cam.update(fields)
    return {"cameras": [cam]}


def _expect_scene_error(tmp_path, data, pattern: str) -> None:
    path = tmp_path / "calib.json"
    path.write_bytes(data if isinstance(data, bytes) else _dump(data))
    with pytest.raises(SceneFormatError) as info:
        read_calib(path)
    _check_user_error(info.value, path)
    assert re.search(pattern, str(info.value)), str(info.value)


@pytest.mark.parametrize("field, value, pattern", [
    # was OverflowError: int too large to convert to float
    ("K", [[10**400, 0, 0], [0, 1, 0], [0, 0, 1]], r"camera CAM K has a number beyond the float64 range"),
    ("translation", [0, 0, 10**309], r"camera CAM translation has a number beyond the float64 range"),
    # were accepted as numbers: strings and booleans converted by numpy
    ("K", [["1", 0, 0], [0, 1, 0], [0, 0, 1]], r"camera CAM K must be a \[3, 3\] list of numbers"),
    ("rotation", [True, 0, 0, 0], r"camera CAM rotation must be a \[4\] list of numbers"),
    ("K", "1", r"camera CAM K must be a \[3, 3\] list of numbers"),
    # ragged lists now say so (was "is not numeric")
    ("K", [[1, 0, 0], [0, 1], [0, 0, 1]], r"camera CAM K must be a \[3, 3\] list of numbers"),
    # was accepted: `$` matches before a trailing newline
    ("name", "CAM\n", r"cameras\[0\] has an invalid camera name 'CAM\\n'"),
    # was accepted (and later an OverflowError in RigInput.build for widths beyond the float range)
    ("width", 10**400, r"camera CAM width/height must be integers in 1\.\.1048576, got 1000.*\.\.\.x3"),
    ("height", MAX_IMAGE_SIDE + 1, r"width/height must be integers in 1\.\.1048576, got 4x1048577"),
    # were accepted, then overflowed the float32 cast (a numpy RuntimeWarning, the camera contributed nothing)
    ("K", [[1e300, 0, 0], [0, 1e300, 0], [0, 0, 1]],
     r"camera CAM K has an entry of 1e\+300 px; focal lengths and principal points are under 1e\+06 px$"),
    ("K", [[500, 0, 2e6], [0, 500, 1], [0, 0, 1]], r"camera CAM K has an entry of 2e\+06 px"),
    ("translation", [0, 0, 1e308], r"camera CAM translation \[0, 0, 1e\+308\] m is more than 1000 m from the ego "
                                   r"origin \(a camera on the vehicle\)$"),
    ("translation", [-1500, 0, 1.5], r"camera CAM translation \[-1500, 0, 1\.5\] m is more than 1000 m"),
])
def test_camera_field_regressions(tmp_path, field, value, pattern):
    _expect_scene_error(tmp_path, _one_camera(**{field: value}), pattern)


@pytest.mark.parametrize("grid, pattern", [
    # was OverflowError: cannot convert float infinity to integer
    ({"x_min": float("-inf"), "x_max": float("inf")}, r"bev_grid x_min is not finite"),
    ({"x_min": -1e308, "x_max": 1e308}, r"bev_grid.* too many cells"),
    ({"resolution": 1e-308}, r"bev_grid.* too many cells"),
    # were accepted as grids of 0 cells (BevGrid rounds 2 m / 1e308 m, and 5e-324 m / 0.5 m, to 0 steps)
    ({"resolution": 1e308}, r"bev_grid.* gives no whole cell"),
    ({"x_min": 0, "x_max": 5e-324}, r"bev_grid.* gives no whole cell"),
    # was OverflowError: int too large to convert to float
    ({"y_max": 10**400}, r"bev_grid y_max has a number beyond the float64 range"),
    # were accepted through float("...") / float(True)
    ({"x_min": "-1"}, r"bev_grid x_min must be a number, got '-1'"),
    ({"resolution": True}, r"bev_grid resolution must be a number, got True"),
    # was "bad bev_grid: 'x_min'" (a KeyError's text)
    ({"x_min": None}, r"bev_grid x_min must be a number, got None"),
])
def test_bev_grid_regressions(tmp_path, grid, pattern):
    g = {"x_min": -1, "x_max": 1, "y_min": -1, "y_max": 1, "resolution": 0.5, **grid}
    _expect_scene_error(tmp_path, {**_one_camera(), "bev_grid": g}, pattern)


def test_bev_grid_missing_key(tmp_path):
    g = {"x_max": 1, "y_min": -1, "y_max": 1, "resolution": 0.5}
    _expect_scene_error(tmp_path, {**_one_camera(), "bev_grid": g}, r"bev_grid lacks key 'x_min'")


def test_unknown_key_with_a_newline_stays_on_one_line(tmp_path):
    # was a two-line message: the key was printed raw
    doc = _one_camera()
    doc["cameras"][0]["a\nb"] = 1
    _expect_scene_error(tmp_path, doc, r"unknown key 'a\\nb' in cameras\[0\]")


@pytest.mark.parametrize("text, pattern", [
    # was ValueError: Exceeds the limit (4300 digits) for integer string conversion
    ("1" * 5000, r"not valid JSON \(ValueError: Exceeds the limit \(4300 digits\)"),
    # was RecursionError: maximum recursion depth exceeded while decoding a JSON array
    ("[" * 100_000 + "]" * 100_000, r"not valid JSON \(RecursionError: maximum recursion depth exceeded"),
])
def test_json_reader_regressions(tmp_path, text, pattern):
    _expect_scene_error(tmp_path, text.encode(), pattern)


def test_huge_entries_give_no_numpy_warning(tmp_path):
    # np.linalg.det of this K and np.linalg.norm of this quaternion overflowed with a RuntimeWarning
    doc = _one_camera(rotation=[1e300, 1e300, 0, 0])
    path = tmp_path / "calib.json"
    path.write_bytes(_dump(doc))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(SceneFormatError, match="camera CAM rotation quaternion has norm inf; it must be unit"):
            read_calib(path)


def test_parse_calib_with_non_string_keys():
    # parse_calib is importable API: sorting mixed key types was a TypeError
    with pytest.raises(SceneFormatError, match=r"x\.json: unknown key '1' in the top level"):
        parse_calib({1: 2, "zzz": 3, "cameras": []}, Path("x.json"))


# --- manifest.json -------------------------------------------------------------------------------------


def _write_model_dir(root: Path, doc, graphs: bool = True) -> Path:
    """A model dir holding `doc` as manifest.json (JSON text) and, with `graphs`, small stand-in ONNX files."""
    root.mkdir(parents=True, exist_ok=True)
    if graphs:
        for name in GRAPH_FILES:
            (root / name).write_bytes(f"stand-in for {name}".encode())
    (root / MANIFEST_NAME).write_bytes(doc if isinstance(doc, bytes) else _dump(doc))
    return root


def _stand_in_manifest(root: Path) -> dict:
    """The shipped manifest with `files` hashing the stand-in graphs of `_write_model_dir`."""
    doc = copy.deepcopy(SHIPPED_MANIFEST)
    _write_model_dir(root, doc)
    doc["files"] = {name: sha256_file(root / name) for name in GRAPH_FILES}
    return doc


def _manifest_outcome(model_dir: Path, verify: bool = False) -> Manifest | None:
    try:
        return read_manifest(model_dir, verify=verify)
    except ModelDirError as e:
        _check_user_error(e, model_dir)
        return None


def _check_valid_manifest(m: Manifest) -> None:
    """What the pipeline relies on in a manifest read_manifest accepted."""
    def positive_int(v) -> bool:
        return type(v) is int and v > 0

    assert positive_int(m.input.height) and positive_int(m.input.width), m.input
    assert positive_int(m.embed_dim) and all(positive_int(v) for v in m.feature_hw), (m.embed_dim, m.feature_hw)
    ours = rasterizer_constants()
    assert set(m.rasterizer) == set(ours) and all(math.isfinite(v) for v in m.rasterizer.values()), m.rasterizer
    for got, want in ((m.input.mean, (0.485, 0.456, 0.406)), (m.input.std, (0.229, 0.224, 0.225))):
        assert len(got) == 3 and all(math.isfinite(v) and abs(v - w) < 1e-9 for v, w in zip(got, want)), got
    assert np.isfinite(m.bev_grid.as_array()).all() and m.bev_grid.height >= 1 and m.bev_grid.width >= 1
    assert m.classes == CLASSES


def test_shipped_manifest_reads_and_verifies(tmp_path):
    m = read_manifest(DEFAULT_MODEL, verify=True)
    _check_valid_manifest(m)
    # a copy with one byte of head.onnx flipped is refused with a one-line message naming the file
    copy_dir = tmp_path / "model"
    copy_dir.mkdir()
    for name in (MANIFEST_NAME, *GRAPH_FILES):
        shutil.copyfile(DEFAULT_MODEL / name, copy_dir / name)
    head = bytearray((copy_dir / "head.onnx").read_bytes())
    head[len(head) // 2] ^= 0x01
    (copy_dir / "head.onnx").write_bytes(bytes(head))
    with pytest.raises(ModelDirError) as info:
        read_manifest(copy_dir, verify=True)
    _check_user_error(info.value, copy_dir / "head.onnx")
    assert "sha256 does not match" in str(info.value)


@PROPERTY
@given(data=st.data())
def test_manifest_graph_files_damaged(tmp_path, data):
    """verify=True: graph files truncated, extended, flipped, deleted or replaced by a folder."""
    root = tmp_path / "model"
    shutil.rmtree(root, ignore_errors=True)
    doc = _stand_in_manifest(root)
    _write_model_dir(root, doc)
    name = data.draw(st.sampled_from(GRAPH_FILES))
    f = root / name
    raw = f.read_bytes()
    how = data.draw(st.sampled_from(["truncate", "extend", "flip", "delete", "folder", "keep"]))
    if how == "truncate":
        f.write_bytes(raw[: data.draw(st.integers(0, len(raw) - 1))])
    elif how == "extend":
        f.write_bytes(raw + data.draw(st.binary(min_size=1, max_size=8)))
    elif how == "flip":
        at = data.draw(st.integers(0, len(raw) - 1))
        f.write_bytes(raw[:at] + bytes([raw[at] ^ data.draw(st.integers(1, 255))]) + raw[at + 1:])
    elif how in ("delete", "folder"):
        f.unlink()
        if how == "folder":
            f.mkdir()
    m = _manifest_outcome(root, verify=True)
    assert (m is not None) == (how == "keep")


@FEW
@given(raw=st.binary(max_size=64) | JSON.map(_dump))
def test_manifest_random_documents(tmp_path, raw):
    """Random bytes and random JSON values (no number literal over 4300 digits, no deep nesting)."""
    _manifest_outcome(_write_model_dir(tmp_path / "model", raw, graphs=False))


def test_manifest_round_trip(tmp_path):
    m = _manifest_outcome(_write_model_dir(tmp_path / "model", SHIPPED_MANIFEST, graphs=False))
    again = Manifest.from_dict(json.loads(json.dumps(m.to_dict())), tmp_path / "x.json")
    assert again == m


# The manifest bugs these found (now fixed in runtime/engine/manifest.py), each as the minimal mutation of the
# shipped manifest that showed it: conversions that raised OverflowError / AttributeError outside the
# caught types, `graphs` checked outside the try, no range checks (NaN, non-positive sizes, short
# mean/std), a file name with a newline printed raw.

def _set(path: tuple, value):
    def edit(doc):
        target = doc
        for step in path[:-1]:
            target = target[step]
        target[path[-1]] = value
        return doc
    return edit


MANIFEST_TRACEBACKS = [
    pytest.param(_set(("embed_dim",), float("inf")), id="embed_dim-Infinity-OverflowError"),
    pytest.param(_set(("opset",), 1e400), id="opset-1e400-OverflowError"),
    pytest.param(_set(("rasterizer", "T_MIN"), 10**400), id="rasterizer.T_MIN-huge-int-OverflowError"),
    pytest.param(_set(("rasterizer",), []), id="rasterizer-list-AttributeError"),
    pytest.param(_set(("files",), "x"), id="files-string-AttributeError"),
    pytest.param(_set(("graphs", "head", "inputs"), 5), id="graphs.head.inputs-int-TypeError"),
    pytest.param(_set(("graphs", "generator", "outputs"), None), id="graphs.generator.outputs-null-TypeError"),
]


@pytest.mark.parametrize("edit", MANIFEST_TRACEBACKS)
def test_manifest_field_regressions(tmp_path, edit):
    _manifest_outcome(_write_model_dir(tmp_path / "model", edit(copy.deepcopy(SHIPPED_MANIFEST)), graphs=False))


# was a traceback: fileio.read_json let json.loads' ValueError (int over 4300 digits) and RecursionError through
@pytest.mark.parametrize("text", ["1" * 5000, "[" * 100_000 + "]" * 100_000], ids=["4300-digits", "deep"])
def test_manifest_json_reader_regressions(tmp_path, text):
    _manifest_outcome(_write_model_dir(tmp_path / "model", text.encode(), graphs=False))


# were a traceback (OverflowError) and an accepted 0-cell grid: BevGrid now refuses both itself
@pytest.mark.parametrize("edit", [
    pytest.param(_set(("bev_grid", "x_max"), float("inf")), id="bev_grid.x_max-Infinity"),
    pytest.param(_set(("bev_grid", "resolution"), 1e308), id="bev_grid-0x0-cells"),
])
def test_manifest_bev_grid_regressions(tmp_path, edit):
    with pytest.raises(UserError, match="bev_grid|BeV"):
        Manifest.from_dict(edit(copy.deepcopy(SHIPPED_MANIFEST)), tmp_path / "manifest.json")


def test_manifest_file_name_with_newline(tmp_path):
    root = tmp_path / "model"
    doc = _stand_in_manifest(root)
    doc["files"]["a\nb"] = "0" * 64
    _manifest_outcome(_write_model_dir(root, doc), verify=True)


MANIFEST_WRONGLY_ACCEPTED = [
    pytest.param(_set(("rasterizer", "ALPHA_MAX"), float("nan")), id="rasterizer-NaN"),
    pytest.param(_set(("input", "mean"), [float("nan")] * 3), id="input.mean-NaN"),
    pytest.param(_set(("input", "std"), [0.229, 0.224]), id="input.std-2-values"),
    pytest.param(_set(("input", "height"), -112), id="input.height-negative"),
    pytest.param(_set(("embed_dim",), 0), id="embed_dim-0"),
    pytest.param(_set(("feature_hw",), [-14, -30]), id="feature_hw-negative"),
]


@pytest.mark.parametrize("edit", MANIFEST_WRONGLY_ACCEPTED)
def test_manifest_wrongly_accepted(tmp_path, edit):
    m = _manifest_outcome(_write_model_dir(tmp_path / "model", edit(copy.deepcopy(SHIPPED_MANIFEST)), graphs=False))
    if m is not None:
        _check_valid_manifest(m)


@PROPERTY
@given(doc=mutated(SHIPPED_MANIFEST))
@example(doc=_set(("rasterizer",), [])(copy.deepcopy(SHIPPED_MANIFEST)))
def test_mutated_manifests_give_manifest_or_model_dir_error(tmp_path, doc):
    _manifest_outcome(_write_model_dir(tmp_path / "model", doc, graphs=False))


@PROPERTY
@given(doc=mutated(SHIPPED_MANIFEST))
@example(doc=_set(("rasterizer", "ALPHA_MAX"), float("nan"))(copy.deepcopy(SHIPPED_MANIFEST)))
def test_mutated_manifests_accepted_are_valid(tmp_path, doc):
    try:
        m = _manifest_outcome(_write_model_dir(tmp_path / "model", doc, graphs=False))
    except Exception:  # tracebacks are the other test's business
        return
    if m is not None:
        _check_valid_manifest(m)
