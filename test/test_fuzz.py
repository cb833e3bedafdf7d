"""Fuzzing msg_tools' PointCloud2 decoder: property-based (hypothesis) and mutation fuzzing,
at least 10,000 messages per run. Every message either converts correctly or raises
CloudFormatError; nothing else, no hang, no allocation sized by unchecked header fields."""
import struct
import tracemalloc

from hypothesis import given, HealthCheck, settings
from hypothesis import strategies as st
import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField

from msg_tools.cloud_decode import cloud_to_xyz, CloudFormatError, POINTFIELD_TYPES
from msg_tools.instances import check_labels, split_instances, UINT32_MAX


CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
SPECIAL = [0.0, -0.0, 1.0, -1.5, 1e-45, 1e-310, 3.4e38, 1e300, float("nan"), float("inf"),
           -float("inf")]


@st.composite
def clouds(draw):
    """A PointCloud2 with random fields/datatypes/offsets/counts/endianness/sizes and the
    x, y, z values the bytes encode (None where the message is knowingly invalid)."""
    names = draw(st.lists(st.sampled_from(["x", "y", "z", "rgb", "intensity", "ring", "t"]),
                          min_size=0, max_size=6, unique=True))
    if draw(st.booleans()):
        names = list(dict.fromkeys(["x", "y", "z"] + names))
    fields, offset = [], 0
    for name in draw(st.permutations(names)):
        datatype = draw(st.sampled_from(list(CODES) + [0, 9]))  # 0, 9: invalid datatypes
        count = draw(st.integers(0, 3))
        offset += draw(st.integers(0, 3))  # padding between fields
        fields.append(PointField(name=name, offset=offset, datatype=datatype, count=count))
        offset += struct.calcsize(CODES.get(datatype, "B")) * max(count, 1)
    point_step = max(0, offset + draw(st.integers(-4, 6)))
    width, height = draw(st.integers(0, 12)), draw(st.integers(0, 3))
    row_step = width * point_step + draw(st.integers(-3, 5))
    bigendian = draw(st.booleans())
    length = max(0, row_step * height + draw(st.sampled_from([0, 0, 0, -1, 1, -7, 13])))
    data = bytearray(draw(st.binary(min_size=length, max_size=length)))
    # fill x, y, z with chosen values so correct conversions can be checked
    values = {}
    e = ">" if bigendian else "<"
    for f in fields:
        if f.name in "xyz" and f.datatype in CODES and f.count >= 1:
            code = CODES[f.datatype]
            col = []
            for i in range(width * height):
                r, c = divmod(i, max(width, 1))
                pos = r * row_step + c * point_step + f.offset
                if code in "fd":
                    v = draw(st.sampled_from(SPECIAL)) if draw(st.booleans()) else \
                        draw(st.floats(-1e6, 1e6))
                    if code == "f" and abs(v) > 3.4028234e38 and v == v:
                        v = float("inf") if v > 0 else -float("inf")  # float32 overflow
                else:
                    lim = 2 ** (8 * struct.calcsize(code) - (code.islower()))
                    v = draw(st.integers(-lim if code.islower() else 0, lim - 1))
                if 0 <= pos and pos + struct.calcsize(code) <= len(data):
                    struct.pack_into(e + code, data, pos, v)
                col.append(v)
            values[f.name] = col
    msg = PointCloud2(height=height, width=width, fields=fields, is_bigendian=bigendian,
                      point_step=point_step, row_step=max(row_step, 0), data=bytes(data),
                      is_dense=draw(st.booleans()))
    return msg, values


def _check(msg, values):
    try:
        out = cloud_to_xyz(msg)
    except CloudFormatError:
        return False
    n = msg.width * msg.height
    assert out.xyz.dtype == np.float32 and out.xyz.ndim == 2 and out.xyz.shape[1] == 3
    assert np.isfinite(out.xyz).all() and len(out.xyz) <= n
    if all(k in values for k in "xyz"):
        with np.errstate(over="ignore", invalid="ignore"):
            expected = np.array([values["x"], values["y"], values["z"]], np.float64).T \
                .astype(np.float32).reshape(-1, 3)
        expected = expected[np.isfinite(expected).all(1)]
        np.testing.assert_array_equal(out.xyz, expected)
    return True


@settings(max_examples=6000, deadline=None, suppress_health_check=list(HealthCheck),
          database=None)
@given(clouds())
def test_property_every_message_converts_correctly_or_raises_the_one_error(case):
    _check(*case)


def _valid_message(rng, n):
    pts = rng.normal(size=(n, 3)).astype(np.float32)
    data = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4")])
    data["x"], data["y"], data["z"] = pts.T
    fields = [PointField(name=k, offset=4 * j, datatype=7, count=1)
              for j, k in enumerate(["x", "y", "z", "intensity"])]
    return PointCloud2(height=1, width=n, fields=fields, is_bigendian=False, point_step=16,
                       row_step=16 * n, data=data.tobytes(), is_dense=True)


def test_mutation_fuzzing_10000_messages():
    rng = np.random.default_rng(20261212)
    outcomes = {"converted": 0, "rejected": 0}
    for i in range(10_000):
        msg = _valid_message(rng, int(rng.integers(1, 64)))
        for _ in range(int(rng.integers(1, 4))):
            kind = rng.integers(0, 9)
            if kind == 0:
                msg.width = int(rng.choice([0, 1, msg.width + 1, 2 ** 32 - 1, msg.width * 3]))
            elif kind == 1:
                msg.height = int(rng.choice([0, 2, 7, 2 ** 32 - 1]))
            elif kind == 2:
                msg.point_step = int(rng.choice([0, 1, 4, 12, 15, 17, 2 ** 31]))
            elif kind == 3:
                msg.row_step = int(rng.choice([0, 1, msg.row_step - 1, msg.row_step + 8,
                                               2 ** 32 - 1]))
            elif kind == 4:
                f = msg.fields[int(rng.integers(0, len(msg.fields)))]
                f.offset = int(rng.choice([0, 3, 13, 15, 16, 2 ** 32 - 1]))
            elif kind == 5:
                f = msg.fields[int(rng.integers(0, len(msg.fields)))]
                f.datatype = int(rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 255]))
            elif kind == 6:
                f = msg.fields[int(rng.integers(0, len(msg.fields)))]
                f.count = int(rng.choice([0, 2, 1000, 2 ** 32 - 1]))
            elif kind == 7:
                raw = bytes(msg.data)
                cut = int(rng.integers(0, len(raw) + 1))
                msg.data = raw[:cut] if rng.random() < 0.5 else raw + bytes(cut)
            else:
                raw = np.frombuffer(bytes(msg.data), np.uint8).copy()
                special = np.array(rng.choice(SPECIAL, size=max(1, len(raw) // 16)), "<f4")
                pos = rng.integers(0, max(1, len(raw) // 4), len(special)) * 4
                for p, v in zip(pos, special.view(np.uint8).reshape(-1, 4)):
                    if p + 4 <= len(raw):
                        raw[p:p + 4] = v
                msg.data = raw.tobytes()
                msg.is_bigendian = bool(rng.random() < 0.3)
        try:
            out = cloud_to_xyz(msg)
        except CloudFormatError:
            outcomes["rejected"] += 1
            continue
        assert np.isfinite(out.xyz).all()
        outcomes["converted"] += 1
    assert outcomes["converted"] > 500 and outcomes["rejected"] > 3000, outcomes


def test_all_points_equal_and_denormals_convert():
    rng = np.random.default_rng(0)
    msg = _valid_message(rng, 50)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4")]
    arr = np.frombuffer(bytes(msg.data), dtype=fields).copy()
    arr["x"], arr["y"], arr["z"] = 1e-45, 1e-45, 2.5
    msg.data = arr.tobytes()
    out = cloud_to_xyz(msg)
    assert out.xyz.shape == (50, 3) and (out.xyz[:, 2] == 2.5).all()


@pytest.mark.parametrize("width,height", [(2 ** 32 - 1, 2 ** 32 - 1), (2 ** 31, 1), (1, 2 ** 31)])
def test_huge_header_claims_allocate_nothing(width, height):
    msg = _valid_message(np.random.default_rng(1), 8)
    msg.width, msg.height = width, height
    msg.row_step = min(2 ** 32 - 1, width * 16)
    tracemalloc.start()
    with pytest.raises(CloudFormatError):
        cloud_to_xyz(msg)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 1_000_000  # bytes: nothing sized by width * height was allocated


def test_max_points_rejects_before_conversion():
    msg = _valid_message(np.random.default_rng(2), 1000)
    with pytest.raises(CloudFormatError, match="max_points"):
        cloud_to_xyz(msg, max_points=999)
    assert len(POINTFIELD_TYPES) == 8


# --- the instance field ------------------------------------------------------------------
LABEL_SPECIAL = [float("nan"), float("inf"), -float("inf"), -1.0, -0.0, 0.5, 2.0, 1e30,
                 4294967295.0, 4294967296.0, -2.0 ** 31]


@st.composite
def labelled_clouds(draw):
    """x, y, z float32 + a 'label' of any datatype, offset and endianness; the label may
    overrun the point (offset + size > point_step), values include NaN / negative / huge."""
    datatype = draw(st.sampled_from(list(CODES)))
    code = CODES[datatype]
    size = struct.calcsize(code)
    label_offset = 12 + draw(st.integers(0, 3))
    point_step = label_offset + size + draw(st.integers(-size, 3))  # < 0: label overruns
    n = draw(st.integers(1, 40))
    bigendian = draw(st.booleans())
    e = ">" if bigendian else "<"
    data = bytearray(point_step * n)
    labels, xyz = [], []
    for i in range(n):
        p = [draw(st.sampled_from([0.0, 1.0, -2.5, float("nan")])) for _ in range(3)]
        if code in "fd":
            v = draw(st.sampled_from(LABEL_SPECIAL)) if draw(st.booleans()) else \
                float(draw(st.integers(0, 5)))
            if code == "f" and abs(v) > 3.4e38 and v == v:
                v = float("inf") if v > 0 else -float("inf")
        else:
            lim = 2 ** (8 * size - code.islower())
            v = draw(st.integers(-lim if code.islower() else 0, lim - 1))
        base = i * point_step
        if base + 12 <= len(data):
            struct.pack_into(e + "fff", data, base, *p)
        if base + label_offset + size <= len(data):
            struct.pack_into(e + code, data, base + label_offset, v)
        labels.append(v)
        xyz.append(p)
    fields = [PointField(name=k, offset=4 * j, datatype=7, count=1) for j, k in enumerate("xyz")]
    fields.append(PointField(name="label", offset=label_offset, datatype=datatype, count=1))
    msg = PointCloud2(height=1, width=n, fields=fields, is_bigendian=bigendian,
                      point_step=max(point_step, 1), row_step=max(point_step, 1) * n,
                      data=bytes(data) if point_step > 0 else bytes(n), is_dense=False)
    return msg, np.array(xyz, np.float32), labels, point_step >= label_offset + size


@settings(max_examples=1500, deadline=None, suppress_health_check=list(HealthCheck),
          database=None)
@given(labelled_clouds(), st.integers(1, 5), st.integers(1, 4))
def test_property_instance_field_any_datatype(case, min_points, max_instances):
    msg, xyz, labels, fits = case
    try:
        out = cloud_to_xyz(msg, field="label")
    except CloudFormatError as exc:
        assert not fits and "label" in str(exc)  # only an overrunning label is refused
        return
    assert fits
    finite = np.isfinite(xyz).all(1)
    np.testing.assert_array_equal(out.xyz, xyz[finite])
    with np.errstate(over="ignore", invalid="ignore"):
        expected = np.array(labels, np.float64)[finite]
    np.testing.assert_array_equal(out.values.astype(np.float64),
                                  expected.astype(out.values.dtype).astype(np.float64))
    check = check_labels(out.values)
    assert len(check.keep) == len(out.xyz) == len(check.ids) + sum(check.dropped.values())
    assert ((check.ids >= 0) & (check.ids <= UINT32_MAX)).all()
    split = split_instances(check.ids, min_points, max_instances)
    ids = [i for i, _ in split.groups]
    assert ids == sorted(set(ids)) and len(ids) <= max_instances
    assert len(ids) + split.skipped_small + split.skipped_cap == len(set(check.ids.tolist()))
    used = np.concatenate([ix for _, ix in split.groups]) if ids else np.zeros(0, int)
    assert len(used) == len(set(used.tolist()))  # disjoint groups
    for instance, index in split.groups:
        assert len(index) >= min_points and (check.ids[index] == instance).all()


def test_100000_one_point_instances_are_all_skipped_quickly():
    """A label per point (e.g. a point id in the label field): nothing to estimate, every
    instance counted, and the split stays O(N log N) (no per-instance Python loop)."""
    import time
    rng = np.random.default_rng(3)
    n = 100_000
    pts = rng.normal(size=(n, 3)).astype(np.float32)
    labels = rng.permutation(n).astype(np.uint32)
    data = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<u4")])
    data["x"], data["y"], data["z"], data["label"] = *pts.T, labels
    fields = [PointField(name=k, offset=4 * j, datatype=7 if k != "label" else 6, count=1)
              for j, k in enumerate(["x", "y", "z", "label"])]
    msg = PointCloud2(height=1, width=n, fields=fields, is_bigendian=False, point_step=16,
                      row_step=16 * n, data=data.tobytes(), is_dense=True)
    t0 = time.perf_counter()
    out = cloud_to_xyz(msg, field="label")
    split = split_instances(check_labels(out.values).ids, min_points=32, max_instances=32)
    elapsed = time.perf_counter() - t0
    assert split.groups == [] and split.skipped_small == n and split.skipped_cap == 0
    assert elapsed < 5.0, elapsed  # measured ~0.02 s; 5 s only catches a per-label loop


@pytest.mark.parametrize("dtype", ["<f4", ">f8", "<i2", ">u4", "<i1", "<u1", ">i4", "<u2"])
def test_mutated_label_values_never_escape_the_rules(dtype):
    """Random bytes in the label (any pattern: NaN payloads, denormals, negative, huge)."""
    rng = np.random.default_rng(int.from_bytes(dtype.encode(), "little"))
    for _ in range(200):
        raw = rng.integers(0, 256, size=np.dtype(dtype).itemsize * 64, dtype=np.uint8)
        values = raw.view(dtype)
        check = check_labels(values)
        kept = values[check.keep].astype(np.float64)
        assert np.array_equal(kept, check.ids.astype(np.float64))
        assert (~check.keep).sum() == sum(check.dropped.values())
