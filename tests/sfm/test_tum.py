import numpy as np
from scipy.spatial.transform import Rotation

from sfm.tum import read_tum, write_tum


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = Rotation.random(5, random_state=1).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(5, 3))
    stamps = np.arange(5) / 24.0
    write_tum(tmp_path / "p.txt", stamps, poses)
    stamps_back, poses_back = read_tum(tmp_path / "p.txt")
    np.testing.assert_allclose(stamps_back, stamps, atol=1e-6)
    np.testing.assert_allclose(poses_back, poses, atol=1e-8)
    first = np.loadtxt(tmp_path / "p.txt")[0]
    np.testing.assert_allclose(first[1:4], poses[0, :3, 3], atol=1e-8)  # tx ty tz first
    np.testing.assert_allclose(np.abs(first[4:]), np.abs(Rotation.from_matrix(
        poses[0, :3, :3]).as_quat()), atol=1e-8)  # then qx qy qz qw
