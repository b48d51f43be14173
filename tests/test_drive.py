"""Drive, DAC, encoder and delay FIFO against closed forms."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from delta_hil.model.daq import DAC, Encoder
from delta_hil.model.kinematics import inverse_kinematics
from delta_hil.model.params import Config, DAQParams, DriveParams
from plant_emulator.drive import Amplifier, Drive
from plant_emulator.plant import Plant


def test_holding_voltage_closed_form_and_locked_current(cfg):
    """Holding still at home: V = Ra tau / (eta N K1); the output does not move, so i = V / Ra."""
    cfg = cfg.replace(drive={"ripple_amplitude": 0.0})
    plant = Plant(cfg)
    tau = plant.dynamics.gravity_torque(plant.theta0)
    v = plant.drive.holding_voltage(tau[0])
    d = cfg.drive
    assert v == pytest.approx(d.Ra * tau[0] / (d.eta * d.N * d.K1))
    assert v == pytest.approx(1.86 * 2.983 / (0.9 * 16 * 0.0724), rel=0.01)
    plant.preset(codes=(plant.dac.code(v),) * 3, current=(v / d.Ra,) * 3)
    for _ in range(500):
        counts = plant.step_volts([v] * 3)
    assert counts == (0, 0, 0)
    assert np.max(np.abs(np.array(plant.theta) - plant.theta0)) < 1e-4
    assert plant.current == pytest.approx([plant.v_applied[0] / d.Ra] * 3, rel=1e-4)


def test_locked_rotor_current_transient_is_first_order():
    """With the output held (omega = 0) the current follows V/R (1 - exp(-t R/L))."""
    d = Drive()
    p = d.params
    sol = solve_ivp(lambda t, i: [d.electrical_pole * i[0] + d.current_forcing(5.0, 0.0)], (0, 5e-3), [0.0],
                    rtol=1e-10, atol=1e-12, dense_output=True)
    for t in (0.3e-3, 1e-3, 5e-3):
        assert sol.sol(t)[0] == pytest.approx(5.0 / p.Ra * (1 - math.exp(-t * p.Ra / p.L)), rel=1e-6)


def test_free_motor_reaches_no_load_speed():
    d = Drive(DriveParams(coulomb=0.0, stribeck_peak=0.0, ripple_amplitude=0.0, viscous=0.02))
    J = d.rotor_inertia

    def f(t, x):
        i, w = x
        return [d.electrical_pole * i + d.current_forcing(6.0, w), d.torques((i, 0.0, 0.0), (0.0, 0.0, 0.0), (w, 0.0, 0.0))[0] / J]

    sol = solve_ivp(f, (0, 2.0), [0.0, 0.0], method="LSODA", rtol=1e-10, atol=1e-12)
    p = d.params
    expected = p.eta * p.N * p.K1 * 6.0 / (p.Ra * p.viscous + p.eta * p.N**2 * p.K1 * p.K2)
    assert sol.y[1, -1] == pytest.approx(expected, rel=1e-6)
    assert d.no_load_speed(6.0) == pytest.approx(expected)


def test_friction_shape():
    d = Drive()
    p = d.params
    assert d.friction(0.0) == 0.0
    assert d.friction(1.0) == pytest.approx(p.coulomb + p.viscous, rel=1e-3)
    assert d.friction(-1.0) == pytest.approx(-d.friction(1.0))
    peak = max(d.friction(w) for w in np.linspace(0, 0.2, 2001))
    assert p.coulomb < peak <= p.stribeck_peak + 0.2 * p.viscous


def test_amplifier_rails():
    amp = Amplifier()
    assert amp(3.0) == 3.0
    assert amp(12.0) == 10.0
    assert amp(-12.0) == -10.0


def test_dac_codes():
    dac = DAC(DAQParams())
    assert dac.lsb == pytest.approx(1.2207e-3, rel=1e-4)
    assert (dac.lo, dac.hi) == (-8192, 8191)
    assert dac.volts(-8192) == -10.0
    assert dac.volts(8191) == pytest.approx(10 - dac.lsb)
    assert dac.code(1.0) == 819
    assert dac.code(-1.0) == -819
    for bad in (8192, -8193, 1.5, "3"):
        with pytest.raises(ValueError, match="DAC code"):
            dac.check(bad)
    for bad in (10.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="DAC voltage"):
            dac.code(bad)


def test_encoder_counts_and_wrap():
    enc = Encoder(DAQParams())
    q = 2 * math.pi / 8000
    assert enc.count(0.0, 0.0) == 0
    assert enc.count(10 * q, 0.0) == 10
    assert enc.count(-q, 0.0) == 2**24 - 1  # 24-bit two's complement wrap
    assert enc.unwrap(2**24 - 1, 0) == -1
    assert enc.unwrap(3, 2**24 - 2) == 2**24 + 3
    assert enc.angle(enc.unwrap(enc.count(-0.3, 0.1), 0), 0.1) == pytest.approx(-0.3, abs=q / 2)
    motor = Encoder(DAQParams(encoder_location="motor", decoding=2, encoder_lines=500), gear_ratio=16)
    assert motor.count(2 * math.pi, 0.0) == 16 * 1000
    big = Encoder(DAQParams(counter_preload=2**24 - 5))
    assert big.count(10 * q, 0.0) == 5


def test_encoder_counts_from_the_plant_wrap_around():
    cfg = Config().replace(daq={"counter_bits": 12, "counter_preload": 5})
    plant = Plant(cfg)
    assert plant.counts == (5,) * 3
    for _ in range(300):  # no voltage: the arms fall and the counters wrap below zero
        counts = plant.step_codes((0, 0, 0))
    expected = [(round((t - t0) * 8000 / (2 * math.pi)) + 5) % 4096 for t, t0 in zip(plant.theta, plant.theta0)]
    assert list(counts) == expected
    assert all(c > 2048 for c in counts)  # wrapped below zero


@pytest.mark.parametrize("delay_ms", [0, 1, 10, 37])
def test_step_reaches_the_motor_exactly_delay_samples_later(delay_ms):
    cfg = Config().replace(timing={"delay_s": delay_ms * 1e-3})
    plant = Plant(cfg)
    applied = []
    for k in range(60):
        plant.step_codes((1000, -1000, 0) if k >= 5 else (0, 0, 0))
        applied.append(plant.codes_applied)
        if k == 5 + delay_ms - 1 and delay_ms:
            assert (1000, -1000, 0) in plant.state().fifo
    first = next(k for k, c in enumerate(applied) if c != (0, 0, 0))
    assert first == 5 + delay_ms
    assert applied[first] == (1000, -1000, 0)
    assert plant.v_applied == pytest.approx((1000 * 10 / 8192, -1000 * 10 / 8192, 0.0))


def test_plant_rejects_bad_inputs():
    plant = Plant()
    for bad, match in [((1, 2), "3 DAC codes"), ((1, 2, 9000), "outside"), ((1, 2, 3.5), "integer"), ((0, 0, None), "integer")]:
        with pytest.raises(ValueError, match=match):
            plant.step_codes(bad)
    for bad, match in [((1.0, float("nan"), 0.0), "finite"), ((0.0, 0.0, float("inf")), "finite"), ((11.0, 0, 0), "outside"), ((1.0,), "3 voltages")]:
        with pytest.raises(ValueError, match=match):
            plant.step_volts(bad)
    assert plant.tick == 0  # nothing was applied


def test_true_state_snapshot():
    plant = Plant()
    plant.step_codes((100, 100, 100))
    s = plant.state()
    assert s.tick == 1
    assert s.t == pytest.approx(1e-3)
    assert len(s.fifo) == 10
    assert s.fifo[-1] == (100, 100, 100)
    assert s.constraint_drift_m < 1e-9
    assert s.p == pytest.approx(tuple(np.array(plant.geometry.fk(s.theta))))
    assert s.theta == pytest.approx(tuple(inverse_kinematics(s.p)), abs=1e-9)


def test_without_input_delay_the_command_acts_in_its_own_sample():
    plant = Plant(Config().replace(timing={"delay_s": 0.0}))
    plant.step_codes((4000, -4000, 2000))
    assert plant.codes_applied == (4000, -4000, 2000)
    assert plant.state().fifo == ()


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_a_positive_volt_raises_its_joint_and_counts_its_counter_up_as_docs_protocol_says(joint):
    """The sign convention a third-party controller needs: +2 V on one joint, against 0 V, for 50 ms from the same
    rest: that joint's angle ends higher and its raw counter ends higher (no wrap this close to the preload)."""
    from plant_emulator.plant import Plant

    from delta_hil.model.params import Config

    cfg = Config()
    end = {}
    for v in (0.0, 2.0):
        plant = Plant(cfg)
        volts = [0.0, 0.0, 0.0]
        volts[joint] = v
        for _ in range(60):
            plant.step_volts(volts)
        end[v] = (plant.theta[joint], plant.counts[joint])
    assert end[2.0][0] > end[0.0][0] + 0.01
    assert end[2.0][1] > end[0.0][1] + 10


@pytest.mark.parametrize("delay, behind", [(1, 1), (10, 10), (10, 3), (37, 20)])
def test_codes_written_late_into_the_fifo_give_the_samples_of_codes_written_at_their_sample(delay, behind):
    """A second formulation of the delay FIFO: a rig advanced with zeros in place of each sample's codes and given
    them ``behind`` samples later (Plant.write_late, as a lockstep plant that runs ahead of its commands does) is in
    the same state after every sample as a rig given each code at its own sample, bit for bit, through random codes
    that drive the arms into their stops and amplifiers switched off and on at random samples."""
    cfg = Config().replace(timing={"delay_s": delay * 1e-3})
    on_time, late = Plant(cfg), Plant(cfg)
    rng = np.random.default_rng(delay * 100 + behind)
    written = []
    for k in range(1500):
        roll = rng.random()
        for p in (on_time, late):  # a PlantControl acts before the sample, on both rigs alike
            if roll < 0.01:
                p.disable()
            elif roll < 0.02:
                p.enable()
        codes = tuple(int(c) for c in rng.integers(-6000, 6001, 3))
        on_time.step_codes(codes)
        late.step_codes((0, 0, 0))
        written.append(codes)
        if k >= behind - 1:
            late.write_late(k - behind + 1, written[k - behind + 1])
        a, b = on_time.state(), late.state()
        assert (a.theta, a.current, a.codes_applied, a.counts) == (b.theta, b.current, b.codes_applied, b.counts), k
    with pytest.raises(ValueError, match="not in the FIFO"):
        late.write_late(late.tick, (0, 0, 0))  # a sample not advanced yet
    with pytest.raises(ValueError, match="not in the FIFO"):
        late.write_late(late.tick - delay - 1, (0, 0, 0))  # its codes have left the FIFO
