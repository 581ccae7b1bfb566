"""Wire conventions: poses, covariance orders and keys (``backend/conventions.py``), checked on random SE(3)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from backend import conventions as conv
from backend.conventions import KeyCodec, PoseKey
from backend.errors import InputError
from backend.factors.specs import PoseUncertainty
from backend.io.graphs import lift_planar_information


def random_poses(seed: int, n: int) -> list[gtsam.Pose3]:
    rng = np.random.default_rng(seed)
    xi = rng.normal(size=(n, 6))
    xi[:, :3] *= 1.5  # rotations well beyond small angles
    xi[:, 3:] *= 20.0
    return [gtsam.Pose3.Expmap(v) for v in xi]


def random_spd(rng: np.random.Generator, n: int = 6) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.diag(rng.uniform(0.1, 2.0, n))


# --- poses ----------------------------------------------------------------------------------------------------


def test_pose_t_q_round_trip_on_random_se3():
    for pose in random_poses(10, 300):
        t, q = conv.pose_to_t_q(pose)
        assert len(t) == 3 and len(q) == 4
        assert q[0] >= 0.0
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        back = conv.pose_from_t_q(t, q)
        assert back.equals(pose, 1e-10)
        # The other sign of the quaternion is the same rotation and maps back to the same canonical form.
        again = conv.pose_from_t_q(t, [-v for v in q])
        assert again.equals(pose, 1e-10)
        assert np.allclose(conv.pose_to_t_q(again)[1], q, atol=1e-12)


def test_pose_to_t_q_matches_gtsam_quaternion_and_translation():
    for pose in random_poses(11, 50):
        t, q = conv.pose_to_t_q(pose)
        np.testing.assert_array_equal(t, pose.translation())
        gq = pose.rotation().toQuaternion()
        ref = np.array([gq.w(), gq.x(), gq.y(), gq.z()])
        ref = ref if ref[0] >= 0 else -ref
        np.testing.assert_allclose(q, ref, atol=1e-15)


def test_pose_from_t_q_normalises_within_tolerance_and_rejects_beyond():
    pose = random_poses(12, 1)[0]
    t, q = conv.pose_to_t_q(pose)
    slightly = [v * (1 + 5e-7) for v in q]
    back = conv.pose_from_t_q(t, slightly)
    assert back.equals(pose, 1e-9)
    with pytest.raises(InputError) as err:
        conv.pose_from_t_q(t, [v * (1 + 1e-3) for v in q], field="pose")
    assert err.value.field == "pose.q_wxyz"
    with pytest.raises(InputError):
        conv.pose_from_t_q([0.0, np.nan, 0.0], q)
    with pytest.raises(InputError):
        conv.pose_from_t_q([0.0, 0.0], q)


def test_pose_from_planar_equals_rz_and_xy():
    rng = np.random.default_rng(13)
    for x, y, theta in rng.uniform(-50, 50, size=(200, 3)):
        theta = theta / 8.0  # well beyond +-pi as well
        pose = conv.pose_from_planar(x, y, theta)
        ref = gtsam.Pose3(gtsam.Rot3.Rz(theta), np.array([x, y, 0.0]))
        assert pose.equals(ref, 1e-12)
        assert pose.translation()[2] == 0.0
        # A planar pose has no roll or pitch.
        np.testing.assert_allclose(pose.rotation().matrix()[2], [0.0, 0.0, 1.0], atol=1e-15)


# --- covariance orders ----------------------------------------------------------------------------------------


def test_ros_to_gtsam_on_a_hand_built_matrix():
    # ROS order [x, y, z, roll, pitch, yaw]; values name the variances and two cross terms.
    ros = np.diag([1.0, 2.0, 3.0, 10.0, 20.0, 30.0])
    ros[0, 3] = ros[3, 0] = 0.5  # x-roll
    ros[2, 4] = ros[4, 2] = 0.25  # z-pitch
    g = conv.ros_to_gtsam(ros)
    # GTSAM order [rx, ry, rz, tx, ty, tz].
    np.testing.assert_array_equal(np.diag(g), [10.0, 20.0, 30.0, 1.0, 2.0, 3.0])
    assert g[0, 3] == g[3, 0] == 0.5  # rx-tx
    assert g[1, 5] == g[5, 1] == 0.25  # ry-tz
    assert np.count_nonzero(g - np.diag(np.diag(g))) == 4
    np.testing.assert_array_equal(conv.gtsam_to_ros(g), ros)


def test_ros_gtsam_permutations_are_inverse_on_random_matrices():
    rng = np.random.default_rng(14)
    for _ in range(50):
        m = rng.normal(size=(6, 6))
        np.testing.assert_array_equal(conv.gtsam_to_ros(conv.ros_to_gtsam(m)), m)
        np.testing.assert_array_equal(conv.ros_to_gtsam(conv.gtsam_to_ros(m)), m)
        g = conv.ros_to_gtsam(m)
        # Element-wise: GTSAM index a holds ROS index ROS_TO_GTSAM[a].
        for a in range(6):
            for b in range(6):
                assert g[a, b] == m[conv.ROS_TO_GTSAM[a], conv.ROS_TO_GTSAM[b]]


def test_covariance_ros_and_covariance_give_the_same_noise_model():
    rng = np.random.default_rng(15)
    for _ in range(20):
        cov_gtsam = random_spd(rng)
        cov_ros = conv.gtsam_to_ros(cov_gtsam)
        a = PoseUncertainty(covariance=cov_gtsam.tolist()).noise_model
        b = PoseUncertainty(covariance_ros=cov_ros.tolist()).noise_model
        np.testing.assert_allclose(a.covariance(), cov_gtsam, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(b.covariance(), a.covariance(), rtol=1e-9, atol=1e-12)
        # A flat row-major list means the same matrix.
        c = PoseUncertainty(covariance_ros=cov_ros.ravel().tolist()).noise_model
        np.testing.assert_allclose(c.covariance(), cov_gtsam, rtol=1e-9, atol=1e-12)


def test_sigmas_equal_a_diagonal_covariance():
    rng = np.random.default_rng(16)
    for _ in range(20):
        sigmas = rng.uniform(1e-3, 2.0, 6)
        a = PoseUncertainty(sigmas=sigmas.tolist()).noise_model
        b = PoseUncertainty(covariance=np.diag(sigmas**2).tolist()).noise_model
        np.testing.assert_allclose(a.covariance(), np.diag(sigmas**2), rtol=1e-12)
        np.testing.assert_allclose(b.covariance(), a.covariance(), rtol=1e-9, atol=1e-15)
        # Same whitening: the sigmas are not reordered.
        e = rng.normal(size=6)
        np.testing.assert_allclose(a.whiten(e), e / sigmas, rtol=1e-12)


def test_information_equals_inverse_covariance():
    rng = np.random.default_rng(17)
    for _ in range(20):
        cov = random_spd(rng)
        info = np.linalg.inv(cov)
        info = 0.5 * (info + info.T)
        a = PoseUncertainty(information=info.tolist()).noise_model
        b = PoseUncertainty(covariance=cov.tolist()).noise_model
        np.testing.assert_allclose(a.covariance(), cov, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(a.information(), b.information(), rtol=1e-8, atol=1e-10)


def test_planar_covariance_lifts_theta_to_rz_and_xy_to_txty():
    cov_xyt = np.array([[4.0, 0.5, 0.1], [0.5, 9.0, 0.2], [0.1, 0.2, 0.25]])
    lifted = conv.lift_planar_covariance(cov_xyt)
    # In-plane block: x -> tx (3), y -> ty (4), theta -> rz (2), cross terms with it.
    np.testing.assert_array_equal(lifted[np.ix_([3, 4, 2], [3, 4, 2])], cov_xyt)
    assert lifted[3, 4] == 0.5 and lifted[2, 3] == 0.1 and lifted[2, 4] == 0.2
    # Out of plane (rx, ry, tz): uncorrelated, one variance, as certain as the most certain in-plane direction
    # (the rule documented in conventions.lift_planar_covariance).
    out = float(np.linalg.eigvalsh(cov_xyt)[0])
    for axis in (0, 1, 5):
        assert lifted[axis, axis] == pytest.approx(out, rel=1e-12)
        others = [b for b in range(6) if b != axis]
        np.testing.assert_array_equal(lifted[axis, others], 0.0)
    assert np.all(np.linalg.eigvalsh(lifted) > 0)
    # The covariance lift is the inverse of the information lift used by the graph readers.
    np.testing.assert_allclose(np.linalg.inv(lift_planar_information(np.linalg.inv(cov_xyt))), lifted,
                               rtol=1e-9, atol=1e-12)
    # Through the spec: 3x3 covariance, 3x3 information and 3 sigmas all lift the same way.
    model = PoseUncertainty(covariance=cov_xyt.tolist()).noise_model
    np.testing.assert_allclose(model.covariance(), lifted, rtol=1e-9, atol=1e-15)
    info_model = PoseUncertainty(information=np.linalg.inv(cov_xyt).tolist()).noise_model
    np.testing.assert_allclose(info_model.covariance(), lifted, rtol=1e-9, atol=1e-12)
    sig = PoseUncertainty(sigmas=[2.0, 3.0, 0.5]).noise_model
    np.testing.assert_allclose(sig.covariance(), conv.lift_planar_covariance(np.diag([4.0, 9.0, 0.25])),
                               rtol=1e-12)
    np.testing.assert_allclose(np.diag(sig.covariance())[[3, 4, 2]], [4.0, 9.0, 0.25], rtol=1e-12)


def test_check_spd_rejects_and_symmetrises():
    rng = np.random.default_rng(18)
    m = random_spd(rng)
    tiny = m.copy()
    tiny[0, 1] += 1e-13 * np.max(np.abs(m))
    sym = conv.check_spd(tiny, "covariance", "covariance")
    np.testing.assert_array_equal(sym, sym.T)
    bad = m.copy()
    bad[0, 1] += 1e-6 * np.max(np.abs(m))
    with pytest.raises(InputError, match="symmetric"):
        conv.check_spd(bad, "covariance", "covariance")
    with pytest.raises(InputError, match="positive definite"):
        conv.check_spd(np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -1e-3]), "covariance", "covariance")
    with pytest.raises(InputError, match="non-finite"):
        conv.check_spd(np.diag([1.0, np.inf, 1.0]), "covariance", "covariance")


# --- keys -----------------------------------------------------------------------------------------------------


def test_key_codec_round_trip_many_robots_and_large_indices():
    codec = KeyCodec()
    robots = ["a", "robot_2", "x.y-z", "R" * 64, "0"]
    indices = [0, 1, 7, 123456, 2**32 + 5, KeyCodec.MAX_INDEX]
    seen: dict[int, tuple[str, PoseKey]] = {}
    for robot in robots:
        for index in indices:
            key = PoseKey(robot, index)
            for kind, encode in (("x", codec.pose), ("v", codec.velocity), ("b", codec.bias)):
                g = encode(key)
                assert g not in seen, f"{kind} {key} collides with {seen.get(g)}"
                seen[g] = (kind, key)
                assert codec.decode(g) == (kind, key)
                assert gtsam.Symbol(g).chr() == ord(kind)
    # Encoding is stable: the same key gives the same GTSAM key, whatever was encoded since.
    assert codec.pose(PoseKey("a", 7)) == next(g for g, v in seen.items() if v == ("x", PoseKey("a", 7)))
    # A second codec assigns slots by first appearance, independently.
    other = KeyCodec()
    assert other.pose(PoseKey("R" * 64, 3)) == codec.pose(PoseKey("a", 3))


def test_key_codec_rejects_an_index_beyond_its_range():
    codec = KeyCodec()
    with pytest.raises(InputError):
        codec.pose(PoseKey("a", KeyCodec.MAX_INDEX + 1))


def test_pose_key_parse_accepts_valid_keys():
    assert PoseKey.parse("a/0") == PoseKey("a", 0)
    assert PoseKey.parse("robot_1.x-y/42") == PoseKey("robot_1.x-y", 42)
    assert PoseKey.parse("R" * 64 + "/999") == PoseKey("R" * 64, 999)
    assert str(PoseKey.parse("b/17")) == "b/17"


@pytest.mark.parametrize(
    "text",
    ["a", "a/-1", "a/01", "a b/1", "R" * 65 + "/1", "/1", "a/", "a/1.5", "a/1/2", "a/x", "", "ä/1", "a/+1"],
)
def test_pose_key_parse_rejects_bad_keys(text):
    with pytest.raises(InputError) as err:
        PoseKey.parse(text, field="key")
    assert err.value.field == "key"


def test_pose_key_parse_rejects_a_trailing_newline():
    with pytest.raises(InputError):
        PoseKey.parse("a/1\n")
