"""PointCloud2 -> (N, 3) float32 xyz, validated before anything is read.

Works on any object with PointCloud2's attributes (height, width, fields, is_bigendian,
point_step, row_step, data), so rclpy messages and rosbags' deserialised messages share it.
Every header value is checked against the data length before an array is made from it, and
fields are read through strided views, so no allocation is sized by an unchecked header.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


# sensor_msgs/PointField datatype constants -> numpy type codes (without byte order).
POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


class CloudFormatError(ValueError):
    """The message is not a usable PointCloud2; the text says what is wrong."""


class DecodedCloud(NamedTuple):
    xyz: np.ndarray  # (M, 3) float32, finite points only, row-major order of the cloud
    num_points: int  # width * height before the finite filter
    field_names: tuple  # every field the message declares (e.g. x, y, z, rgb, intensity)
    # (M,) values of the requested extra field (its own datatype, e.g. an instance label) for
    # the same finite points as xyz, row for row; None when no field was requested.
    values: np.ndarray | None = None


class CloudLayout(NamedTuple):
    """A PointCloud2 header checked against its data: every field lies inside every point."""

    height: int
    width: int
    point_step: int
    row_step: int
    raw: np.ndarray  # the data as uint8, exactly row_step * height bytes
    fields: dict  # name -> (offset, datatype, count), in declaration order
    order: str  # "<" or ">"


def _as_bytes(data) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else \
            np.frombuffer(data.tobytes(), np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast("B"), np.uint8)
    except TypeError:
        return np.frombuffer(bytes(data), np.uint8)


def _header(msg, max_points: int | None) -> tuple:
    """The size fields of msg, checked against each other and max_points."""
    try:
        height, width = int(msg.height), int(msg.width)
        point_step, row_step = int(msg.point_step), int(msg.row_step)
        fields = list(msg.fields)
        bigendian = bool(msg.is_bigendian)
        data = msg.data
    except (AttributeError, TypeError, ValueError) as exc:
        raise CloudFormatError(f"not a PointCloud2 message: {exc}") from None
    if height < 0 or width < 0 or point_step < 0 or row_step < 0:
        raise CloudFormatError("negative height, width, point_step or row_step")
    if height == 0 or width == 0:
        raise CloudFormatError("empty cloud (width or height is 0)")
    n = height * width
    if max_points is not None and n > max_points:
        raise CloudFormatError(f"cloud has {n} points, more than max_points={max_points}")
    if point_step == 0:
        raise CloudFormatError("point_step is 0")
    if row_step < width * point_step:
        raise CloudFormatError(f"row_step {row_step} is smaller than width * point_step "
                               f"({width} * {point_step})")
    raw = _as_bytes(data)
    if raw.size != row_step * height:
        raise CloudFormatError(f"data length {raw.size} does not equal row_step * height "
                               f"({row_step} * {height} = {row_step * height})")
    return height, width, point_step, row_step, raw, fields, bigendian


def cloud_layout(msg, max_points: int | None = None) -> CloudLayout:
    """Validate a PointCloud2-like message's header and fields; raises CloudFormatError.

    Every field is checked (not only the ones read later), so a message with any field that
    does not fit its point is rejected whatever the caller reads from it."""
    height, width, point_step, row_step, raw, fields, bigendian = _header(msg, max_points)
    by_name = {}
    for f in fields:
        try:
            name, offset = str(f.name), int(f.offset)
            datatype, count = int(f.datatype), int(f.count)
        except (AttributeError, TypeError, ValueError):
            raise CloudFormatError("malformed PointField entry") from None
        if name in by_name:
            raise CloudFormatError(f"duplicate field name '{name}'")
        if datatype not in POINTFIELD_TYPES:
            raise CloudFormatError(f"field '{name}' has unknown datatype {datatype}")
        size = np.dtype(POINTFIELD_TYPES[datatype]).itemsize
        if offset < 0 or count < 0 or offset + size * max(count, 1) > point_step:
            raise CloudFormatError(f"field '{name}' (offset {offset}, {max(count, 1)} x {size} "
                                   f"bytes) lies beyond point_step {point_step}")
        by_name[name] = (offset, datatype, count)
    return CloudLayout(height, width, point_step, row_step, raw, by_name,
                       ">" if bigendian else "<")


def read_field(layout: CloudLayout, name: str, what: str = "field") -> np.ndarray:
    """(height * width,) values of one field in its own datatype (native byte order), the
    first element where count > 1. `what` names the field's role in error messages."""
    if name not in layout.fields:
        raise CloudFormatError(f"missing {what} '{name}' (fields: "
                               f"{', '.join(layout.fields) or 'none'})")
    offset, datatype, count = layout.fields[name]
    if count < 1:
        raise CloudFormatError(f"{what} '{name}' has count {count}")
    dtype = np.dtype(layout.order + POINTFIELD_TYPES[datatype])
    # A strided view: cloud_layout guarantees every element lies inside the data.
    view = np.ndarray((layout.height, layout.width), dtype=dtype, buffer=layout.raw,
                      offset=offset, strides=(layout.row_step, layout.point_step))
    return view.reshape(-1)


def cloud_to_xyz(msg, max_points: int | None = None, field: str | None = None) -> DecodedCloud:
    """Decode the x, y, z fields of a PointCloud2-like message (and optionally one more).

    Any datatype, field order and offset, padding, count > 1 (the first element is used),
    big-endian data, organised clouds (flattened row by row). NaN / Inf points are dropped
    whatever is_dense says. `field` (e.g. an instance label) is read the same way and returned
    as DecodedCloud.values for the kept points. Raises CloudFormatError for anything
    inconsistent.
    """
    layout = cloud_layout(msg, max_points)
    columns = [read_field(layout, axis) for axis in ("x", "y", "z")]
    values = read_field(layout, field, "instance field") if field else None
    with np.errstate(over="ignore", invalid="ignore"):
        xyz = np.stack(columns, 1).astype(np.float32, copy=False)  # stack already copied
    finite = np.isfinite(xyz)
    if not finite.all():  # the flat test first: the per-row reduction costs 50x more
        keep = finite.all(1)
        xyz = xyz[keep]
        values = values[keep] if values is not None else None
    if values is not None:
        values = values.astype(values.dtype.newbyteorder("="), copy=True)  # own, native copy
    return DecodedCloud(np.ascontiguousarray(xyz), layout.height * layout.width,
                        tuple(layout.fields), values)
