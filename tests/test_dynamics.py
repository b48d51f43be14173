"""The reduced Delta model against a separately written KKT formulation and physical laws."""
import numpy as np
import pytest

from delta_hil.model.kinematics import forward_kinematics, inverse_kinematics
from delta_hil.model.dynamics import friction_torque
from delta_hil.model.params import DriveParams, RobotParams
from plant_emulator.dynamics import DeltaDynamics
from plant_emulator.plant import Plant

EZ = np.array([0.0, 0.0, 1.0])


def kkt_accelerations(rp: RobotParams, th, w, tau, f, rotor=0.0, alpha=10.0, beta=10.0):
    """Augmented Lagrange-multiplier model in (p_ddot, theta_ddot, lambda), Baumgarte-stabilised."""
    p = forward_kinematics(th, rp)
    m_t = rp.m_p + 3 * rp.m_b
    I = (rp.m_a / 3 + rp.m_b) * rp.a**2 + rotor
    G = (rp.m_a / 2 + rp.m_b) * rp.g * rp.a
    u = [np.array([np.cos(ph), np.sin(ph), 0.0]) for ph in rp.phi]
    s = [p + (rp.h - rp.r) * u[i] - rp.a * (np.cos(th[i]) * u[i] + np.sin(th[i]) * EZ) for i in range(3)]
    Bp = [rp.a * (-np.sin(th[i]) * u[i] + np.cos(th[i]) * EZ) for i in range(3)]
    Bpp = [-rp.a * (np.cos(th[i]) * u[i] + np.sin(th[i]) * EZ) for i in range(3)]
    # p_dot from the velocity constraints s_i . (p_dot - B_i' w_i) = 0
    pd = np.linalg.solve(np.array(s), np.array([s[i] @ Bp[i] * w[i] for i in range(3)]))
    sd = [pd - Bp[i] * w[i] for i in range(3)]
    A = np.zeros((9, 9))
    rhs = np.zeros(9)
    A[0:3, 0:3] = m_t * np.eye(3)
    for i in range(3):
        A[0:3, 6 + i] = -2 * s[i]
    rhs[0:3] = f - m_t * rp.g * EZ
    for i in range(3):
        cx = p[0] * np.cos(rp.phi[i]) + p[1] * np.sin(rp.phi[i]) + rp.h - rp.r
        A[3 + i, 3 + i] = I
        A[3 + i, 6 + i] = -2 * rp.a * (cx * np.sin(th[i]) - p[2] * np.cos(th[i]))
        rhs[3 + i] = tau[i] - G * np.cos(th[i])
        c = 0.5 * (s[i] @ s[i] - rp.b**2)
        cd = s[i] @ sd[i]
        A[6 + i, 0:3] = s[i]
        A[6 + i, 3 + i] = -s[i] @ Bp[i]
        rhs[6 + i] = s[i] @ Bpp[i] * w[i] ** 2 - sd[i] @ sd[i] - 2 * alpha * cd - beta**2 * c
    x = np.linalg.solve(A, rhs)
    return x[3:6], x[0:3]


def test_reduced_model_equals_kkt_on_random_states():
    rng = np.random.default_rng(7)
    rp = RobotParams()
    for rotor in (0.0, 2.56e-3):
        dyn = DeltaDynamics(rp, rotor_inertia=rotor)
        for _ in range(50):
            th = inverse_kinematics([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(-0.55, -0.3)])
            w, tau, f = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3), rng.uniform(-5, 5, 3)
            tdd, pdd = dyn.accelerations(th, w, tau, f)
            tdd_k, pdd_k = kkt_accelerations(rp, th, w, tau, f, rotor)
            scale = max(1.0, np.max(np.abs(tdd_k)))
            assert np.max(np.abs(tdd - tdd_k)) < 1e-9 * scale
            assert np.max(np.abs(pdd - pdd_k)) < 1e-9 * max(1.0, np.max(np.abs(pdd_k)))


def test_bias_on_arrays_gives_the_kkt_accelerations():
    """M and tau_bias of many states at once (the reference table's input map): M^-1 (tau - tau_bias) is the KKT
    formulation's theta_ddot, and the friction model on arrays equals it per speed."""
    rng = np.random.default_rng(11)
    rp = RobotParams()
    dyn = DeltaDynamics(rp, rotor_inertia=2.56e-3)
    p = np.column_stack([rng.uniform(-0.2, 0.2, 40), rng.uniform(-0.2, 0.2, 40), rng.uniform(-0.55, -0.3, 40)])
    th = np.array([inverse_kinematics(x) for x in p])
    w, tau = rng.uniform(-3, 3, (40, 3)), rng.uniform(-3, 3, (40, 3))
    M, bias = dyn.bias_many(th, w, p)
    for n in range(40):
        tdd_k, _ = kkt_accelerations(rp, th[n], w[n], tau[n], np.zeros(3), 2.56e-3)
        tdd = np.linalg.solve(M[n], tau[n] - bias[n])
        assert np.max(np.abs(tdd - tdd_k)) < 1e-9 * max(1.0, np.max(np.abs(tdd_k)))
    dp = DriveParams()
    omega = np.linspace(-3.0, 3.0, 61)
    assert np.allclose(friction_torque(dp, omega, np), [friction_torque(dp, x) for x in omega], rtol=1e-14, atol=1e-15)


def test_static_holding_torque_at_home():
    dyn = DeltaDynamics()
    tau = dyn.gravity_torque(inverse_kinematics([0, 0, -0.4]))
    assert tau == pytest.approx([1.86] * 3, rel=0.01)
    tdd, _ = dyn.accelerations(inverse_kinematics([0, 0, -0.4]), np.zeros(3), tau)
    assert np.max(np.abs(tdd)) < 1e-12


def test_energy_is_conserved_in_free_motion(ideal_cfg):
    """10 s of the plant's own integrator, no friction or damping, constant conservative torque."""
    start = [0.05, -0.02, -0.55]
    plant = Plant(ideal_cfg, start_m=start)
    dyn = plant.dynamics
    tau0 = dyn.gravity_torque(inverse_kinematics(start))
    codes = [plant.dac.code(v) for v in tau0 / plant.drive.torque_per_amp * ideal_cfg.drive.Ra]
    v = np.array([plant.dac.volts(c) for c in codes])
    plant.preset(codes=codes, current=v / ideal_cfg.drive.Ra, omega=(0.4, -0.3, 0.2))  # with K2 = 0 the current stays
    tau = plant.drive.torque_per_amp * np.array(plant.current)

    def energy():
        return dyn.energy(plant.theta, plant.omega) - tau @ np.array(plant.theta)

    e0 = energy()
    kin0 = 0.5 * dyn.inertia * np.sum(np.square(plant.omega))
    worst = 0.0
    moved = 0.0
    for _ in range(10_000):
        plant.step_codes(codes)
        worst = max(worst, abs(energy() - e0))
        moved = max(moved, np.max(np.abs(np.array(plant.theta) - plant.theta0)))
    assert moved > 0.01  # it really oscillated
    assert worst < 1e-4 * kin0
    assert worst < 1e-4 * abs(e0)
