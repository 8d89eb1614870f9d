"""Tests of umereg.inputs.as_points."""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest

from umereg.errors import InputError
from umereg.inputs import as_points
from umereg.io import PointCloudData


def _no_warnings(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return fn(*args, **kwargs)


def test_array_passes_through_as_float64_contiguous():
    arr = np.arange(30, dtype=np.float32).reshape(10, 3)
    out = _no_warnings(as_points, arr)
    assert out.dtype == np.float64 and out.shape == (10, 3) and out.flags.c_contiguous
    np.testing.assert_array_equal(out, arr)
    out[0, 0] = -1.0  # a copy: the caller's array is untouched
    assert arr[0, 0] == 0.0


def test_extra_columns_dropped_and_views_made_contiguous():
    arr = np.arange(50.0).reshape(10, 5)
    out = as_points(arr)
    np.testing.assert_array_equal(out, arr[:, :3])
    strided = np.asfortranarray(arr)[::2]
    assert as_points(strided).flags.c_contiguous


def test_list_and_int_input():
    out = as_points([[1, 2, 3], [4, 5, 6]])
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, [[1, 2, 3], [4, 5, 6]])
    assert as_points(np.ones((4, 3), dtype=np.int16)).dtype == np.float64


def test_nan_rows_dropped_with_counted_warning():
    arr = np.random.default_rng(0).normal(size=(10, 3))
    arr[1, 0] = np.nan
    arr[4, 2] = np.inf
    arr[7] = -np.inf
    with pytest.warns(UserWarning, match=r"source cloud: dropped 3 of 10 rows with NaN/Inf"):
        out = as_points(arr, name="source")
    np.testing.assert_array_equal(out, arr[[0, 2, 3, 5, 6, 8, 9]])
    assert out.flags.c_contiguous


def test_nan_in_dropped_columns_is_ignored():
    arr = np.ones((5, 4))
    arr[:, 3] = np.nan  # e.g. an intensity column
    assert _no_warnings(as_points, arr).shape == (5, 3)


def test_all_nan_and_empty():
    with pytest.raises(InputError, match=r"target cloud has no finite points \(all 4 rows are NaN/Inf\)"):
        as_points(np.full((4, 3), np.nan), name="target")
    with pytest.raises(InputError, match="source cloud is empty"):
        as_points(np.empty((0, 3)), name="source")
    with pytest.raises(InputError, match="cloud is empty"):
        as_points([])


def test_wrong_shapes_and_types():
    with pytest.raises(InputError, match="has 2 columns; need at least 3"):
        as_points(np.zeros((5, 2)))
    with pytest.raises(InputError, match=r"got shape \(3,\)"):
        as_points(np.zeros(3))
    with pytest.raises(InputError, match=r"got shape \(2, 3, 3\)"):
        as_points(np.zeros((2, 3, 3)))
    with pytest.raises(InputError, match="not numeric"):
        as_points([["a", "b", "c"]])
    with pytest.raises(InputError, match="not numeric"):
        as_points(np.ones((3, 3), dtype=bool))
    with pytest.raises(InputError, match="not numeric"):
        as_points(np.ones((3, 3), dtype=complex))
    with pytest.raises(InputError, match="not a numeric"):
        as_points([[1, 2, 3], [1, 2]])
    with pytest.raises(InputError, match="is None"):
        as_points(None)
    with pytest.raises(InputError, match="got bytes"):
        as_points(b"\x00" * 24)


def test_path_and_point_cloud_data(tmp_path):
    data = np.arange(40, dtype=np.float32).reshape(10, 4)
    data[3, 1] = np.nan
    path = tmp_path / "000000.bin"
    data.tofile(path)
    with pytest.warns(UserWarning, match=r"source cloud \(.*000000.bin\): dropped 1 of 10"):
        out = as_points(str(path), name="source")
    assert out.shape == (9, 3)
    with pytest.warns(UserWarning):
        assert as_points(path).shape == (9, 3)
    cloud = PointCloudData(np.ones((6, 3)), {"intensity": np.zeros(6)})
    np.testing.assert_array_equal(as_points(cloud), np.ones((6, 3)))
    with pytest.raises(InputError, match="missing.pcd: file not found"):
        as_points(tmp_path / "missing.pcd")


def _fake_open3d_class(module: str, name: str, **attrs):
    cls = type(name, (), attrs)
    cls.__module__ = module
    return cls


def test_open3d_duck_typing_without_importing_open3d():
    had_open3d = "open3d" in sys.modules
    pts = np.random.default_rng(1).normal(size=(20, 3))
    Legacy = _fake_open3d_class("open3d.cpu.pybind.geometry", "PointCloud")
    legacy = Legacy()
    legacy.points = pts.tolist()  # open3d's Vector3dVector behaves like a sequence of rows
    np.testing.assert_array_equal(as_points(legacy), pts)

    class _Tensor:
        def __init__(self, a):
            self._a = a

        def cpu(self):
            return self

        def numpy(self):
            return self._a

    class _Attrs:
        positions = _Tensor(pts.astype(np.float32))

    Tensor = _fake_open3d_class("open3d.cpu.pybind.t.geometry", "PointCloud")
    tcloud = Tensor()
    tcloud.point = _Attrs()
    np.testing.assert_allclose(as_points(tcloud), pts, atol=1e-6)
    assert ("open3d" in sys.modules) == had_open3d  # as_points never imports open3d


def test_non_open3d_object_with_points_attribute_is_not_special():
    class Thing:
        points = [[1, 2, 3]]

    with pytest.raises(InputError, match="not numeric|shape"):
        as_points(Thing())
