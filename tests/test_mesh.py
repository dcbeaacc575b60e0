"""TetMesh validation: each malformed input gets a clear error naming the problem."""

import numpy as np
import pytest

from nvmg_warp.errors import InvalidMeshError, InvertedTetError
from nvmg_warp.mesh import TetMesh, boundary_faces, signed_volumes, unique_edges

P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=np.float64)
T = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])


def test_valid_mesh_passes_and_dtypes():
    m = TetMesh(P, np.array([[0, 1, 2, 3], [1, 4, 2, 3]])).validate()
    assert m.points.dtype == np.float64 and m.tets.dtype == np.int32
    assert m.vertex_count == 5 and m.tet_count == 2
    np.testing.assert_allclose(m.volumes(), [1 / 6, 1 / 3], rtol=1e-12)


@pytest.mark.parametrize("points, tets, match", [
    (P[:, :2], T, r"expected shape \(N, 3\)"),
    (P, T[:, :3], r"expected shape \(K, 4\)"),
    (np.where(np.eye(5, 3, dtype=bool), np.nan, P), T, "NaN/inf"),
    (P, T + 10, "out of range"),
    (P, T.astype(float), "integer dtype"),
    (P.astype(str), T, "real dtype"),
])
def test_bad_inputs_raise(points, tets, match):
    with pytest.raises(InvalidMeshError, match=match):
        TetMesh(points, tets)


def test_validate_catches_duplicates_inversion_and_empty():
    with pytest.raises(InvalidMeshError, match="duplicate tets"):
        TetMesh(P[:4], [[0, 1, 2, 3], [1, 0, 3, 2]]).validate()
    with pytest.raises(InvertedTetError) as ei:
        TetMesh(P[:4], [[0, 2, 1, 3]]).validate()
    assert list(ei.value.indices) == [0]
    with pytest.raises(InvertedTetError, match="degenerate"):
        TetMesh(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], float), [[0, 1, 2, 3]]).validate()
    with pytest.raises(InvalidMeshError, match="no tetrahedra"):
        TetMesh(P, np.zeros((0, 4), int)).validate()
    with pytest.raises(InvalidMeshError, match="repeat a vertex"):
        TetMesh(P, [[0, 1, 1, 3]]).validate()
    with pytest.raises(InvalidMeshError, match="not used"):
        TetMesh(P, [[0, 1, 2, 3]]).validate()


def test_boundary_and_edges_of_single_tet():
    f = boundary_faces(np.array([[0, 1, 2, 3]]))
    assert f.shape == (4, 3)
    # outward: each face normal points away from the opposite vertex
    c = P[:4].mean(0)
    for tri in f:
        n = np.cross(P[tri[1]] - P[tri[0]], P[tri[2]] - P[tri[0]])
        assert np.dot(n, P[tri].mean(0) - c) > 0
    assert unique_edges(np.array([[0, 1, 2, 3]])).shape == (6, 2)
    assert signed_volumes(P, np.array([[0, 2, 1, 3]]))[0] < 0
