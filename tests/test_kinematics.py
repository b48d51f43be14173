import numpy as np
import pytest

from delta_hil.model.kinematics import (
    UnreachablePoseError, forward_kinematics, inverse_kinematics, jacobian, jacobian_dot_theta_dot,
)
from delta_hil.model.params import RobotParams


def test_check_values_from_the_notes():
    assert np.degrees(inverse_kinematics([0, 0, -0.4])) == pytest.approx([-0.866] * 3, abs=1e-3)
    assert np.degrees(inverse_kinematics([0.2, 0, -0.4])) == pytest.approx([21.67, -28.29, -28.29], abs=1e-2)


def _workspace_grid():
    # the paper's circle (r = 200 mm, z = -400 mm) and a box around it
    for x in np.linspace(-0.22, 0.22, 9):
        for y in np.linspace(-0.22, 0.22, 9):
            for z in np.linspace(-0.55, -0.30, 6):
                yield np.array([x, y, z])


def test_ik_then_fk_round_trip_over_workspace():
    n = 0
    for p in _workspace_grid():
        try:
            th = inverse_kinematics(p)
        except UnreachablePoseError:
            continue
        n += 1
        assert np.max(np.abs(forward_kinematics(th) - p)) < 1e-9
    assert n > 300
    for a in np.linspace(0, 2 * np.pi, 37):
        p = np.array([0.2 * np.cos(a), 0.2 * np.sin(a), -0.4])
        assert np.max(np.abs(forward_kinematics(inverse_kinematics(p)) - p)) < 1e-9


def test_lower_arm_lengths_hold_after_fk():
    rp = RobotParams()
    th = np.radians([10.0, -20.0, 35.0])
    p = forward_kinematics(th)
    for phi, t in zip(rp.phi, th):
        u = np.array([np.cos(phi), np.sin(phi), 0.0])
        elbow = (rp.r + rp.a * np.cos(t)) * u + rp.a * np.sin(t) * np.array([0, 0, 1.0])
        assert np.linalg.norm(p + rp.h * u - elbow) == pytest.approx(rp.b, abs=1e-12)
    assert p[2] < 0  # the lower assembly


@pytest.mark.parametrize("p", [[0, 0, -0.9], [0.6, 0, -0.4], [0, 0, -0.05]])
def test_unreachable_poses_raise(p):
    with pytest.raises(UnreachablePoseError):
        inverse_kinematics(p)
    assert issubclass(UnreachablePoseError, ValueError)


def test_fk_without_assembly_raises():
    with pytest.raises(UnreachablePoseError):
        # elbows 0.5 m apart vertically, more than two lower arms of 0.2 m can span
        forward_kinematics(np.radians([90.0, -90.0, -90.0]), RobotParams(b=0.2))


def test_bad_shapes_and_nan_rejected():
    with pytest.raises(ValueError, match="3 components"):
        inverse_kinematics([0, 0])
    with pytest.raises(ValueError, match="finite"):
        forward_kinematics([0, np.nan, 0])


def test_jacobian_equals_finite_differences_of_fk():
    rng = np.random.default_rng(1)
    for _ in range(20):
        th = inverse_kinematics([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-0.5, -0.35)])
        J = jacobian(th)
        eps = 1e-6
        fd = np.column_stack([(forward_kinematics(th + eps * e) - forward_kinematics(th - eps * e)) / (2 * eps) for e in np.eye(3)])
        assert np.max(np.abs(J - fd)) < 1e-8


def test_jdot_thetadot_equals_finite_differences_along_a_path():
    rng = np.random.default_rng(2)
    for _ in range(10):
        th = inverse_kinematics([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), -0.42])
        w = rng.uniform(-2, 2, 3)
        # d/dt (J(theta(t)) w) at constant w, theta(t) = th + w t, is J_dot w
        eps = 1e-6
        fd = (jacobian(th + eps * w) @ w - jacobian(th - eps * w) @ w) / (2 * eps)
        assert np.max(np.abs(jacobian_dot_theta_dot(th, w) - fd)) < 1e-6
