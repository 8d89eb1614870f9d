"""Tests of umereg.io: every format round-trips on synthetic files, every real file in
../shared/data loads, and every bad input raises a clear InputError."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from umereg.errors import InputError
from umereg.io import (
    SUPPORTED_FORMATS,
    PointCloudData,
    detect_format,
    read_cloud,
    read_points,
    read_transform,
    write_ply,
    write_transform,
)

OFFSET = np.array([1.0e6, -2.0e6, 3.0e5])  # UTM-scale coordinates


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


@pytest.fixture
def far_cloud(rng) -> np.ndarray:
    """float64 cloud 10^6 m from the origin with sub-mm detail."""
    return OFFSET + rng.uniform(-50.0, 50.0, size=(200, 3))


# ----------------------------------------------------------------- format detection


def test_supported_formats_and_detection():
    assert {".bin", ".pcd.bin", ".pcd", ".ply", ".npy", ".npz", ".xyz", ".txt", ".csv",
            ".las", ".laz"} <= set(SUPPORTED_FORMATS)  # fmt: skip
    assert detect_format("a/000000.bin") == ".bin"
    assert detect_format("LIDAR_TOP.PCD.BIN") == ".pcd.bin"
    assert detect_format("scan.PcD") == ".pcd"
    with pytest.raises(InputError, match="FPFH"):
        detect_format("cloud_bin_0.fpfh.bin")
    with pytest.raises(InputError, match="unknown point-cloud file extension '.obj'"):
        detect_format("mesh.obj")


# ---------------------------------------------------------------------- raw .bin


def test_kitti_bin_round_trip(tmp_path, rng):
    data = rng.normal(scale=20.0, size=(500, 4)).astype(np.float32)
    path = tmp_path / "000000.bin"
    data.tofile(path)
    cloud = read_cloud(path)
    assert isinstance(cloud, PointCloudData) and cloud.path == path
    assert cloud.points.dtype == np.float64 and cloud.points.shape == (500, 3)
    np.testing.assert_array_equal(cloud.points, data[:, :3].astype(np.float64))
    np.testing.assert_array_equal(cloud.attributes["intensity"], data[:, 3])
    np.testing.assert_array_equal(read_points(str(path)), cloud.points)
    # suffix detection is case-insensitive
    upper = tmp_path / "SCAN.BIN"
    data.tofile(upper)
    assert read_cloud(upper).points.shape == (500, 3)


def test_nuscenes_pcd_bin_round_trip(tmp_path, rng):
    data = rng.normal(scale=20.0, size=(300, 5)).astype(np.float32)
    data[:, 4] = rng.integers(0, 32, 300)
    path = tmp_path / "sweep.pcd.bin"
    data.tofile(path)
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, data[:, :3])
    np.testing.assert_array_equal(cloud.attributes["ring"], data[:, 4])
    np.testing.assert_array_equal(cloud.attributes["intensity"], data[:, 3])


def test_truncated_bin(tmp_path, rng):
    path = tmp_path / "cut.bin"
    rng.normal(size=(10, 4)).astype(np.float32).tofile(path)
    path.write_bytes(path.read_bytes()[:-6])
    with pytest.raises(InputError, match=r"cut.bin.*not a multiple of 16"):
        read_cloud(path)
    nus = tmp_path / "cut.pcd.bin"
    rng.normal(size=(11, 4)).astype(np.float32).tofile(nus)  # 176 bytes: 16-byte rows, not 20
    with pytest.raises(InputError, match="not a multiple of 20"):
        read_cloud(nus)


def test_garbage_bin_rejected(tmp_path, rng):
    path = tmp_path / "random.bin"
    path.write_bytes(rng.integers(0, 256, 16 * 4000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="does not look like a KITTI"):
        read_cloud(path)


def test_feature_file_renamed_to_bin(tmp_path, rng):
    n, dim = 50, 33
    path = tmp_path / "features.bin"  # 8 + 50*33*8 = 13208 bytes, a multiple of 16
    path.write_bytes(struct.pack("<ii", dim, n) + rng.random((n, dim)).tobytes())
    with pytest.raises(InputError, match="feature file"):
        read_cloud(path)


# -------------------------------------------------------------------------- PCD

@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(tmp_path, rng, encoding):
    from pypcd4 import Encoding, PointCloud

    n = 400
    xyz = rng.normal(scale=10.0, size=(n, 3)).astype(np.float32)
    intensity = np.round(rng.uniform(0, 255, n)).astype(np.float32)
    ring = (np.arange(n) % 16).astype(np.uint16)
    pc = PointCloud.from_points(
        [xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity, ring],
        ("x", "y", "z", "intensity", "ring"),
        (np.float32, np.float32, np.float32, np.float32, np.uint16),
    )
    path = tmp_path / f"{encoding}.pcd"
    pc.save(path, encoding=Encoding(encoding))
    assert f"DATA {encoding}\n".encode() in path.read_bytes()[:400]
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.points, xyz, atol=1e-6)  # ascii has 10 decimals
    np.testing.assert_array_equal(cloud.attributes["intensity"], intensity)
    np.testing.assert_array_equal(cloud.attributes["ring"], ring)
    assert cloud.attributes["ring"].dtype == np.uint16


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_float64_far_from_origin(tmp_path, far_cloud, encoding):
    from pypcd4 import Encoding, PointCloud

    zeros = np.zeros(len(far_cloud), dtype=np.float32)  # keeps the data compressible
    pc = PointCloud.from_points(
        [far_cloud[:, 0], far_cloud[:, 1], far_cloud[:, 2], zeros],
        ("x", "y", "z", "intensity"),
        (np.float64, np.float64, np.float64, np.float32),
    )
    path = tmp_path / "far.pcd"
    pc.save(path, encoding=Encoding(encoding))
    assert f"DATA {encoding}\n".encode() in path.read_bytes()[:400]
    points = read_points(path)
    assert np.abs(points - far_cloud).max() < 1e-6


def test_pcd_normals_and_packed_rgb(tmp_path, rng):
    from pypcd4 import Encoding, PointCloud

    n = 100
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    rgb = rng.integers(0, 256, size=(n, 3)).astype(np.uint8)
    packed = PointCloud.encode_rgb(rgb)
    pc = PointCloud.from_points(
        [*xyz.T, *normals.T, packed, np.ones(n, np.float32)],
        ("x", "y", "z", "normal_x", "normal_y", "normal_z", "rgb", "curvature"),
        (np.float32,) * 8,
    )
    path = tmp_path / "normals.pcd"
    pc.save(path, encoding=Encoding.BINARY)
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.attributes["normals"], normals)
    np.testing.assert_array_equal(cloud.attributes["rgb"], rgb)
    assert cloud.attributes["rgb"].dtype == np.uint8
    assert set(cloud.attributes) == {"normals", "rgb", "curvature"}


def _pcd_header(fields, sizes, types, counts, n, data, height=1):
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
        f"TYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
        f"WIDTH {n // height}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def test_pcd_count_gt_1_and_padding_binary(tmp_path, rng):
    """PCL-style binary file: a COUNT 3 field and a '_' padding field."""
    n = 20
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (4,)),
                      ("sig", "<f4", (3,)), ("label", "<i4")])  # fmt: skip
    rec = np.zeros(n, dtype)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["sig"] = rng.normal(size=(n, 3))
    rec["label"] = np.arange(n) - 5
    path = tmp_path / "pcl_binary.pcd"
    header = _pcd_header(["x", "y", "z", "_", "sig", "label"], [4, 4, 4, 1, 4, 4],
                         ["F", "F", "F", "U", "F", "I"], [1, 1, 1, 4, 3, 1], n, "binary")  # fmt: skip
    path.write_bytes(header + rec.tobytes())
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, xyz)
    assert set(cloud.attributes) == {"sig", "label"}
    np.testing.assert_array_equal(cloud.attributes["sig"], rec["sig"])
    np.testing.assert_array_equal(cloud.attributes["label"], rec["label"])


def test_pcd_count_gt_1_binary_compressed_pcl_layout(tmp_path, rng):
    """PCL's binary_compressed stores each field as an N x COUNT plane."""
    import lzf

    n = 64
    xyz = np.round(rng.normal(size=(n, 3)), 2).astype(np.float32)
    sig = np.round(rng.normal(size=(n, 3)), 1).astype(np.float32)
    planes = b"".join(np.ascontiguousarray(xyz[:, j]).tobytes() for j in range(3)) + sig.tobytes()
    compressed = lzf.compress(planes)
    assert compressed is not None
    header = _pcd_header(["x", "y", "z", "sig"], [4, 4, 4, 4], ["F"] * 4, [1, 1, 1, 3], n,
                         "binary_compressed")  # fmt: skip
    path = tmp_path / "pcl_compressed.pcd"
    path.write_bytes(header + struct.pack("<II", len(compressed), len(planes)) + compressed)
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, xyz)
    np.testing.assert_array_equal(cloud.attributes["sig"], sig)


def test_pcd_organized_with_nan_kept(tmp_path):
    n = 12
    xyz = np.arange(n * 3, dtype=np.float32).reshape(n, 3)
    xyz[[2, 7]] = np.nan
    header = _pcd_header(["x", "y", "z"], [4, 4, 4], ["F"] * 3, [1, 1, 1], n, "ascii", height=3)
    body = "\n".join(" ".join("nan" if np.isnan(v) else f"{v:g}" for v in row) for row in xyz)
    path = tmp_path / "organized.pcd"
    path.write_bytes(header + body.encode() + b"\n")
    points = read_points(path)
    assert points.shape == (n, 3)  # read_cloud keeps rows exactly as stored
    assert np.isnan(points).any(axis=1).sum() == 2


def test_pcd_truncated_and_garbage(tmp_path, rng):
    from pypcd4 import Encoding, PointCloud

    pc = PointCloud.from_xyz_points(rng.normal(size=(100, 3)).astype(np.float32))
    good = tmp_path / "good.pcd"
    pc.save(good, encoding=Encoding.BINARY)
    raw = good.read_bytes()
    whole_rows = tmp_path / "rows.pcd"  # cut at a record boundary: pypcd4 alone would accept it
    whole_rows.write_bytes(raw[:-12 * 5])
    with pytest.raises(InputError, match=r"rows.pcd: truncated PCD .*POINTS 100, data holds 95"):
        read_cloud(whole_rows)
    mid = tmp_path / "mid.pcd"
    mid.write_bytes(raw[:-7])
    with pytest.raises(InputError, match="mid.pcd: corrupt or truncated PCD"):
        read_cloud(mid)
    text = tmp_path / "text.pcd"
    text.write_text("hello\nthis is not a point cloud\n")
    with pytest.raises(InputError, match="text.pcd: invalid PCD header: missing or invalid"):
        read_cloud(text)
    noise = tmp_path / "noise.pcd"
    noise.write_bytes(rng.integers(0, 256, 2000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="noise.pcd: not a PCD file"):
        read_cloud(noise)
    spaced = tmp_path / "spaced.pcd"  # PCL tolerates runs of spaces/tabs, pypcd4 does not
    spaced.write_bytes(_pcd_header(["x", "y", "z"], [4, 4, 4], ["F"] * 3, [1, 1, 1], 1, "ascii")
                       + b"1  2\t3\n")  # fmt: skip
    with pytest.raises(InputError, match="spaced.pcd: malformed or truncated ASCII PCD"):
        read_cloud(spaced)
    no_xyz = tmp_path / "no_xyz.pcd"
    PointCloud.from_points(np.ones((3, 2), np.float32), ("a", "b"), (np.float32,) * 2).save(
        no_xyz, encoding=Encoding.ASCII
    )
    with pytest.raises(InputError, match="no x/y/z field"):
        read_cloud(no_xyz)


# -------------------------------------------------------------------------- PLY


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_float64_far(tmp_path, rng, far_cloud, binary):
    n = len(far_cloud)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(n, 3)).astype(np.uint8)
    intensity = rng.random(n).astype(np.float32)
    ring = rng.integers(0, 64, n).astype(np.int64)
    path = tmp_path / f"far_{binary}.ply"
    write_ply(path, far_cloud, {"normals": normals, "rgb": rgb, "intensity": intensity,
                                "ring": ring}, binary=binary)  # fmt: skip
    assert (b"binary_little_endian" in path.read_bytes()[:200]) == binary
    cloud = read_cloud(path)
    assert np.abs(cloud.points - far_cloud).max() < 1e-6
    np.testing.assert_array_equal(cloud.attributes["normals"], normals)
    np.testing.assert_array_equal(cloud.attributes["rgb"], rgb)
    assert cloud.attributes["rgb"].dtype == np.uint8
    np.testing.assert_array_equal(cloud.attributes["intensity"], intensity)
    np.testing.assert_array_equal(cloud.attributes["ring"], ring)


def test_ply_float32_points_and_2d_attribute(tmp_path, rng):
    pts = rng.normal(size=(30, 3)).astype(np.float32)
    feats = rng.normal(size=(30, 2))
    path = tmp_path / "f32.ply"
    write_ply(path, pts, {"feat": feats})
    assert b"property float x" in path.read_bytes()[:300]
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, pts)
    np.testing.assert_array_equal(cloud.attributes["feat_0"], feats[:, 0])
    np.testing.assert_array_equal(cloud.attributes["feat_1"], feats[:, 1])


@pytest.mark.parametrize("text", [True, False])
def test_ply_mesh_big_endian_and_faces(tmp_path, rng, text):
    import plyfile

    verts = np.zeros(4, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("quality", ">f4")])
    xyz = OFFSET + rng.normal(size=(4, 3))
    verts["x"], verts["y"], verts["z"] = xyz.T
    verts["quality"] = [1, 2, 3, 4]
    faces = np.array([([0, 1, 2],), ([0, 2, 3],)], dtype=[("vertex_indices", "i4", (3,))])
    ply = plyfile.PlyData(
        [plyfile.PlyElement.describe(verts, "vertex"), plyfile.PlyElement.describe(faces, "face")],
        text=text, byte_order=">",
    )  # fmt: skip
    path = tmp_path / "mesh.ply"
    ply.write(str(path))
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.points, xyz, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(cloud.attributes["quality"], [1, 2, 3, 4])
    assert cloud.attributes["quality"].dtype.isnative


def test_ply_bad_files(tmp_path, rng):
    bad = tmp_path / "garbage.ply"
    bad.write_bytes(b"this is not\na ply file\n")
    with pytest.raises(InputError, match="garbage.ply: not a PLY file"):
        read_cloud(bad)
    write_ply(tmp_path / "good.ply", rng.normal(size=(50, 3)))
    raw = (tmp_path / "good.ply").read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(raw[:-100])
    with pytest.raises(InputError, match="cut.ply: corrupt or truncated PLY"):
        read_cloud(cut)
    write_ply(tmp_path / "good_ascii.ply", rng.normal(size=(50, 3)), binary=False)
    lines = (tmp_path / "good_ascii.ply").read_text().splitlines()
    cut_ascii = tmp_path / "cut_ascii.ply"
    cut_ascii.write_text("\n".join(lines[:-10]) + "\n")
    with pytest.raises(InputError, match="cut_ascii.ply: truncated or malformed ASCII PLY"):
        read_cloud(cut_ascii)
    header_only = tmp_path / "header_only.ply"
    header_only.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement face 2\n"
                            b"property list uchar int vertex_indices\nend_header\n")  # fmt: skip
    with pytest.raises(InputError, match="header_only.ply: .*PLY"):
        read_cloud(header_only)


def test_write_ply_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match=r"points must be a numeric \(N, 3\) array"):
        write_ply(tmp_path / "a.ply", np.zeros((5, 2)))
    with pytest.raises(InputError, match="attribute 'intensity' has shape"):
        write_ply(tmp_path / "a.ply", np.zeros((5, 3)), {"intensity": np.zeros(4)})
    with pytest.raises(InputError, match="cannot write file"):
        write_ply(tmp_path / "missing_dir" / "a.ply", np.zeros((5, 3)))


# --------------------------------------------------------------------- npy / npz


def test_npy_and_npz(tmp_path, far_cloud, rng):
    n = len(far_cloud)
    arr = np.column_stack([far_cloud, rng.random(n)])
    np.save(tmp_path / "a.npy", arr)
    cloud = read_cloud(tmp_path / "a.npy")
    np.testing.assert_array_equal(cloud.points, far_cloud)
    np.testing.assert_array_equal(cloud.attributes["col3"], arr[:, 3])

    rec = np.zeros(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f4")])
    rec["x"], rec["y"], rec["z"] = far_cloud.T
    np.save(tmp_path / "rec.npy", rec)
    np.testing.assert_array_equal(read_points(tmp_path / "rec.npy"), far_cloud)

    normals = rng.normal(size=(n, 3))
    np.savez(tmp_path / "named.npz", points=far_cloud, normals=normals, meta=np.arange(3))
    cloud = read_cloud(tmp_path / "named.npz")
    np.testing.assert_array_equal(cloud.points, far_cloud)
    np.testing.assert_array_equal(cloud.attributes["normals"], normals)
    assert "meta" not in cloud.attributes  # not per-point
    np.savez_compressed(tmp_path / "xyz.npz", xyz=far_cloud.astype(np.float32), other=np.zeros(2))
    assert read_points(tmp_path / "xyz.npz").shape == (n, 3)
    np.savez(tmp_path / "single.npz", far_cloud)
    np.testing.assert_array_equal(read_points(tmp_path / "single.npz"), far_cloud)


def test_npy_npz_bad(tmp_path):
    np.savez(tmp_path / "many.npz", a=np.zeros((4, 3)), b=np.zeros((4, 3)))
    with pytest.raises(InputError, match=r"many.npz: holds 2 arrays \(a, b\) and none is named 'points'"):
        read_cloud(tmp_path / "many.npz")
    np.save(tmp_path / "flat.npy", np.zeros(9))
    with pytest.raises(InputError, match=r"flat.npy: array has shape \(9,\)"):
        read_cloud(tmp_path / "flat.npy")
    np.save(tmp_path / "two.npy", np.zeros((5, 2)))
    with pytest.raises(InputError, match=r"shape \(5, 2\)"):
        read_cloud(tmp_path / "two.npy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickled"):
        read_cloud(tmp_path / "obj.npy")
    (tmp_path / "junk.npy").write_bytes(b"not numpy at all")
    with pytest.raises(InputError, match="junk.npy: not a valid .npy"):
        read_cloud(tmp_path / "junk.npy")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 broken zip")
    with pytest.raises(InputError, match="junk.npz"):
        read_cloud(tmp_path / "junk.npz")


# ------------------------------------------------------------------------- text


@pytest.mark.parametrize("suffix", [".xyz", ".txt", ".csv"])
@pytest.mark.parametrize("header", [False, True])
def test_text_round_trip(tmp_path, far_cloud, rng, suffix, header):
    n = len(far_cloud)
    intensity = rng.random(n)
    table = np.column_stack([far_cloud, intensity])
    sep = "," if suffix == ".csv" else " "
    path = tmp_path / f"cloud{suffix}"
    head = sep.join(["x", "y", "z", "intensity"]) if header else ""
    np.savetxt(path, table, fmt="%.17g", delimiter=sep, header=head, comments="")
    cloud = read_cloud(path)
    assert np.abs(cloud.points - far_cloud).max() < 1e-6
    key = "intensity" if header else "col3"
    np.testing.assert_array_equal(cloud.attributes[key], intensity)


def test_text_variants(tmp_path):
    path = tmp_path / "pts.txt"  # .pts style: a point count, comments, tabs
    path.write_text("# exported\n3\n1\t2\t3\n4 5 6\n\n# end\n7 8 9\n")
    np.testing.assert_array_equal(read_points(path), [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    csv = tmp_path / "normals.csv"
    csv.write_text("X, Y, Z, nx, ny, nz\n1, 2, 3, 0, 0, 1\n4, 5, 6, 1, 0, 0\n")
    cloud = read_cloud(csv)
    np.testing.assert_array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(cloud.attributes["normals"], [[0, 0, 1], [1, 0, 0]])


def test_text_bad(tmp_path):
    two = tmp_path / "two.txt"
    two.write_text("1 2\n3 4\n5 6\n")
    with pytest.raises(InputError, match="two.txt: has 2 columns; need at least 3"):
        read_cloud(two)
    one = tmp_path / "one.xyz"
    one.write_text("1\n2\n3\n")
    with pytest.raises(InputError, match="has 1 column;"):
        read_cloud(one)
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("x,y,z\n1,2,3\n4,5\n")
    with pytest.raises(InputError, match="ragged.csv: malformed text data"):
        read_cloud(ragged)
    words = tmp_path / "words.txt"
    words.write_text("just some prose\nwith no numbers\n")
    with pytest.raises(InputError, match="words.txt: no numeric data rows"):
        read_cloud(words)


# -------------------------------------------------------------------------- LAS


def test_las_laz_round_trip(tmp_path, rng):
    laspy = pytest.importorskip("laspy")
    n = 300
    scale = 1e-4
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = OFFSET
    header.scales = np.array([scale, scale, scale])
    las = laspy.LasData(header)
    xyz = OFFSET + np.round(rng.uniform(-100, 100, size=(n, 3)) / scale) * scale
    las.x, las.y, las.z = xyz.T
    las.intensity = rng.integers(0, 65535, n).astype(np.uint16)
    las.classification = rng.integers(0, 10, n).astype(np.uint8)
    las.gps_time = rng.uniform(0, 1000, n)
    las.red, las.green, las.blue = (rng.integers(0, 65535, (3, n))).astype(np.uint16)
    for suffix in (".las", ".laz"):
        path = tmp_path / f"cloud{suffix}"
        las.write(str(path))
        cloud = read_cloud(path)
        assert cloud.points.dtype == np.float64
        assert np.abs(cloud.points - xyz).max() < 1e-6  # on the LAS grid: exact to float64
        np.testing.assert_array_equal(cloud.attributes["intensity"], las.intensity)
        np.testing.assert_array_equal(cloud.attributes["classification"], las.classification)
        np.testing.assert_array_equal(cloud.attributes["time"], las.gps_time)
        assert cloud.attributes["rgb"].shape == (n, 3)


def test_las_without_laspy(tmp_path, monkeypatch):
    path = tmp_path / "cloud.las"
    path.write_bytes(b"LASF" + b"\x00" * 300)
    monkeypatch.setitem(sys.modules, "laspy", None)
    with pytest.raises(InputError, match=r"cloud.las: .*pip install 'umereg\[las\]'"):
        read_cloud(path)


def test_las_corrupt(tmp_path):
    pytest.importorskip("laspy")
    path = tmp_path / "bad.las"
    path.write_bytes(b"not a las file" * 30)
    with pytest.raises(InputError, match="bad.las"):
        read_cloud(path)


# ------------------------------------------------------------ generic bad input


def test_missing_unknown_empty(tmp_path):
    with pytest.raises(InputError, match="nope.pcd: file not found"):
        read_cloud(tmp_path / "nope.pcd")
    (tmp_path / "mesh.obj").write_text("v 1 2 3\n")
    with pytest.raises(InputError, match="mesh.obj: unknown point-cloud file extension"):
        read_cloud(tmp_path / "mesh.obj")
    for name in ("empty.bin", "empty.pcd", "empty.ply", "empty.txt", "empty.npy"):
        (tmp_path / name).write_bytes(b"")
        with pytest.raises(InputError, match=f"{name}: file is empty"):
            read_cloud(tmp_path / name)
    with pytest.raises(InputError, match="is a directory"):
        read_cloud(tmp_path)
    with pytest.raises(InputError, match="must be a str or os.PathLike"):
        read_cloud(123)  # type: ignore[arg-type]


def test_point_cloud_data_validation_and_select():
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        PointCloudData(np.zeros((4, 2)), {})
    with pytest.raises(InputError, match="attribute 'i'"):
        PointCloudData(np.zeros((4, 3)), {"i": np.zeros(3)})
    cloud = PointCloudData(np.arange(12.0).reshape(4, 3), {"i": np.arange(4)}, "a.ply")
    assert cloud.path == Path("a.ply") and len(cloud) == 4 and cloud.n_points == 4
    sub = cloud.select(np.array([True, False, True, False]))
    np.testing.assert_array_equal(sub.attributes["i"], [0, 2])
    np.testing.assert_array_equal(sub.points[1], [6, 7, 8])


# ------------------------------------------------------------------- transforms


def _rigid(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3] = q
    T[:3, 3] = OFFSET + rng.normal(size=3)
    return T


def test_transform_round_trips(tmp_path, rng):
    T = _rigid(rng)
    write_transform(tmp_path / "T.json", T, rmse=0.012, n_inliers=np.int64(42), method="umereg")
    doc = json.loads((tmp_path / "T.json").read_text())
    assert doc["rmse"] == 0.012 and doc["n_inliers"] == 42 and len(doc["T_target_source"]) == 4
    np.testing.assert_array_equal(read_transform(tmp_path / "T.json"), T)
    write_transform(tmp_path / "T.txt", T)
    assert len((tmp_path / "T.txt").read_text().split()) == 12
    assert len((tmp_path / "T.txt").read_text().splitlines()) == 1
    np.testing.assert_array_equal(read_transform(tmp_path / "T.txt"), T)
    write_transform(tmp_path / "T.npy", T)
    np.testing.assert_array_equal(read_transform(tmp_path / "T.npy"), T)
    (tmp_path / "T4.txt").write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in T))
    np.testing.assert_array_equal(read_transform(tmp_path / "T4.txt"), T)
    M = read_transform(tmp_path / "T.txt")
    assert M.dtype == np.float64 and M.shape == (4, 4)


def test_transform_bad(tmp_path, rng):
    with pytest.raises(InputError, match="nope.txt: file not found"):
        read_transform(tmp_path / "nope.txt")
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="holds 3 numbers; a transform needs 12"):
        read_transform(tmp_path / "bad.txt")
    (tmp_path / "word.txt").write_text("1 0 0 0 abc\n")
    with pytest.raises(InputError, match="'abc' is not a number"):
        read_transform(tmp_path / "word.txt")
    (tmp_path / "scaled.txt").write_text("2 0 0 0 0 2 0 0 0 0 2 0\n")
    with pytest.raises(InputError, match="not a rotation"):
        read_transform(tmp_path / "scaled.txt")
    (tmp_path / "row.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0 1 2 3 1\n")
    with pytest.raises(InputError, match="last row"):
        read_transform(tmp_path / "row.txt")
    (tmp_path / "bad.json").write_text('{"R": 1}')
    with pytest.raises(InputError, match="no 'T_target_source' key"):
        read_transform(tmp_path / "bad.json")
    with pytest.raises(InputError, match="must be 4x4"):
        write_transform(tmp_path / "x.json", np.eye(3))
    with pytest.raises(InputError, match="unknown transform file extension"):
        write_transform(tmp_path / "x.yaml", np.eye(4))
    with pytest.raises(InputError, match="not JSON serialisable"):
        write_transform(tmp_path / "x.json", np.eye(4), obj=object())


# -------------------------------------------------------------------- real data


def _real_cloud_files(root: Path) -> list[Path]:
    files = []
    for path in sorted(root.rglob("*")):
        name = path.name.lower()
        if not path.is_file() or "benchmarks" in path.parts or name.endswith(".fpfh.bin"):
            continue
        if name.endswith((".bin", ".pcd", ".ply")):
            files.append(path)
    return files


@pytest.mark.shared_data
def test_every_real_file_loads(shared_data):
    files = _real_cloud_files(shared_data)
    kinds = {p.relative_to(shared_data).parts[0] for p in files}
    assert {"kitti", "nuscenes", "no_gt", "velodyne_pair", "open3d_feature", "3dmatch",
            "bunny"} <= kinds  # fmt: skip
    for path in files:
        cloud = read_cloud(path)
        pts = cloud.points
        assert pts.dtype == np.float64 and pts.ndim == 2 and pts.shape[1] == 3, path
        assert pts.shape[0] > 1000, path
        finite = np.isfinite(pts).all(axis=1)
        assert finite.mean() > 0.9, path
        extent = np.ptp(pts[finite], axis=0).max()
        assert 0.05 < extent < 500.0, (path, extent)  # bunny ~0.15 m, lidar <= ~400 m
        for key, value in cloud.attributes.items():
            assert value.shape[0] == pts.shape[0], (path, key)
        rel = path.relative_to(shared_data).as_posix()
        if rel.startswith("kitti/"):
            assert 110_000 < pts.shape[0] < 130_000
            assert set(cloud.attributes) == {"intensity"}
            assert 0.0 <= cloud.attributes["intensity"].min() <= cloud.attributes["intensity"].max() <= 1.0
        elif rel.startswith("nuscenes/"):
            ring = cloud.attributes["ring"]
            assert ring.min() >= 0 and ring.max() <= 31 and np.all(ring == np.round(ring))
        elif rel.startswith("open3d_feature/"):
            normals = cloud.attributes["normals"]
            np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
            assert cloud.attributes["rgb"].dtype == np.uint8
        elif rel.startswith(("no_gt/", "velodyne_pair/")):
            assert "intensity" in cloud.attributes


@pytest.mark.shared_data
def test_real_binary_compressed_pcd(shared_data):
    path = shared_data / "no_gt" / "velodyne_source.pcd"
    assert b"DATA binary_compressed" in path.read_bytes()[:600]
    cloud = read_cloud(path)
    assert cloud.points.shape == (106825, 3)
    assert cloud.attributes["intensity"].dtype == np.uint8
    t = cloud.attributes["timestamp"]
    assert t.dtype == np.float64 and 0.0 < np.ptp(t) < 0.2  # one 10 Hz sweep


@pytest.mark.shared_data
def test_real_fpfh_files_are_rejected(shared_data):
    for path in sorted((shared_data / "open3d_feature").glob("*.fpfh.bin")):
        with pytest.raises(InputError, match="FPFH feature file"):
            read_cloud(path)


@pytest.mark.shared_data
def test_real_transform_file(shared_data):
    T = read_transform(shared_data / "velodyne_pair" / "T_target_source_estimated.txt")
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, 3], [0.485657, 0.10642, -0.0131581])
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-4)
