"""The Splats container and the 3DGS .ply format: round trips, the on-disk layout, malformed files."""

from __future__ import annotations

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from dostwins.render.splats import SH_C0, SplatError, Splats, read_ply, write_ply


def random_splats(n: int, degree: int, seed: int = 0) -> Splats:
    rng = np.random.default_rng(seed)
    return Splats(rng.normal(size=(n, 3)), rng.normal(size=(n, 4)), np.exp(rng.uniform(-5, -1, (n, 3))),
                  rng.uniform(0.01, 0.99, n), rng.normal(size=(n, (degree + 1) ** 2, 3)))


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_ply_round_trip(tmp_path, degree):
    s = random_splats(257, degree)
    back = read_ply(write_ply(s, tmp_path / "s.ply"))
    assert back.sh_degree == degree and len(back) == 257
    for f in ("means", "sh"):
        np.testing.assert_array_equal(getattr(back, f), getattr(s, f))
    np.testing.assert_allclose(back.quats, s.quats, atol=1e-6)  # renormalised on reading
    np.testing.assert_allclose(back.scales, s.scales, rtol=1e-6)
    np.testing.assert_allclose(back.opacities, s.opacities, rtol=1e-5)


def test_ply_layout_is_the_3dgs_one(tmp_path):
    s = random_splats(5, 2)
    v = PlyData.read(str(write_ply(s, tmp_path / "s.ply")))["vertex"].data
    names = list(v.dtype.names)
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[9:9 + 24] == [f"f_rest_{i}" for i in range(24)]
    assert names[33:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    # raw values: logit opacity, log scale, channel-major f_rest (all red coefficients first)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])), s.opacities, rtol=1e-5)
    np.testing.assert_allclose(np.exp(v["scale_1"]), s.scales[:, 1], rtol=1e-6)
    np.testing.assert_array_equal(v["f_rest_0"], s.sh[:, 1, 0])
    np.testing.assert_array_equal(v["f_rest_8"], s.sh[:, 1, 1])  # green starts after the 8 red ones
    np.testing.assert_array_equal(v["f_rest_17"], s.sh[:, 2, 2])
    assert np.all(v["nx"] == 0)


def test_reading_a_file_written_by_another_tool(tmp_path):
    # unnormalised quaternion, no normals, ASCII: what trainers may write
    arr = np.zeros(2, dtype=[(p, "f4") for p in ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0",
                                                    "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")])
    for k, val in {"x": [1, 2], "f_dc_0": [0.5, -0.5], "opacity": [0, 2], "scale_0": [-3, -4], "rot_0": [2, 4]}.items():
        arr[k] = val
    PlyData([PlyElement.describe(arr, "vertex")], text=True).write(str(tmp_path / "a.ply"))
    s = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(s.quats, [[1, 0, 0, 0]] * 2)
    np.testing.assert_allclose(s.opacities, [0.5, 1 / (1 + np.exp(-2))], rtol=1e-6)
    np.testing.assert_allclose(s.rgb[:, 0], [0.5 + SH_C0 * 0.5, 0.5 - SH_C0 * 0.5], rtol=1e-6)
    assert s.sh_degree == 0


def _write(tmp_path, drop=(), extra_rest=0, values=None):
    props = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(extra_rest)] + [
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    arr = np.zeros(3, dtype=[(p, "f4") for p in props if p not in drop])
    arr["rot_0"] = 1
    for k, val in (values or {}).items():
        arr[k] = val
    path = tmp_path / "bad.ply"
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))
    return path


@pytest.mark.parametrize("make, message", [
    (lambda t: _write(t, drop=("opacity",)), r"missing vertex properties \['opacity'\]"),
    (lambda t: _write(t, extra_rest=4), r"f_rest_\*|degree"),
    (lambda t: _write(t, values={"x": [0, np.nan, 0]}), r"non-finite x/y/z"),
    (lambda t: _write(t, values={"rot_0": [1, 0, 1]}), r"vertex 1 has a zero rotation"),
])
def test_malformed_files_are_refused_naming_file_and_field(tmp_path, make, message):
    path = make(tmp_path)
    with pytest.raises(SplatError, match=message) as e:
        read_ply(path)
    assert str(path) in str(e.value)


def test_not_a_ply_and_missing_files(tmp_path):
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"not a ply at all\n")
    with pytest.raises(SplatError, match="not a readable .ply"):
        read_ply(junk)
    truncated = tmp_path / "t.ply"
    data = write_ply(random_splats(50, 1), tmp_path / "ok.ply").read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(SplatError, match="t.ply"):
        read_ply(truncated)
    with pytest.raises(SplatError, match="no such file"):
        read_ply(tmp_path / "none.ply")


def test_container_checks_and_helpers():
    with pytest.raises(SplatError, match=r"sh must be \(N, K, 3\)"):
        Splats(np.zeros((2, 3)), np.ones((2, 4)), np.ones((2, 3)), np.ones(2), np.zeros((3, 4, 3)))
    with pytest.raises(SplatError, match=r"5 SH coefficients"):
        Splats(np.zeros((2, 3)), np.ones((2, 4)), np.ones((2, 3)), np.ones(2), np.zeros((2, 5, 3)))
    with pytest.raises(SplatError, match="non-zero"):
        Splats(np.zeros((1, 3)), np.zeros((1, 4)), np.ones((1, 3)), np.ones(1), np.zeros((1, 1, 3)))
    a, b = random_splats(3, 0), random_splats(4, 2, seed=1)
    c = Splats.concat([a, b])
    assert len(c) == 7 and c.sh_degree == 2 and not c.sh[:3, 1:].any()
    np.testing.assert_allclose(c.subset(np.arange(3, 7)).sh, b.sh)
    cov = a.covariances()
    np.testing.assert_allclose(np.linalg.eigvalsh(cov), np.sort(a.scales.astype(np.float64) ** 2, axis=1), rtol=1e-5)
