"""A control law of one's own, plugged in without editing delta-hil: ADRC written from the paper's equations."""
from controller.laws import ControlLaw, Estimate


class MyADRC(ControlLaw):
    """v = (theta*'' - psi_hat - k1 (omega_hat - omega*) - k0 (theta_hat - theta*)) / b0, per joint."""

    name = "my-adrc"  # what users type after --controller when it is registered as an entry point
    # dbc_name stays "custom": ControllerStatus.Law reports a law from outside the package

    def volts(self, k: int, theta: tuple[float, float, float], est: Estimate) -> tuple[list[float], list[float]]:
        c = self.ctx  # the law's context: gains k0, k1, b0 per joint, the reference table, the delay d, ...
        ref = c.reference.row(k)  # (theta*, theta*', theta*'', p*) at tick k [rad, rad/s, rad/s^2, m]
        volts, psi = [], []
        for j in range(3):
            e = est.theta[j] - ref[0][j]  # observer's angle minus the reference
            e_dot = est.omega[j] - ref[1][j]
            psi_hat = est.z[j][0]  # the lumped disturbance, cancelled
            volts.append((ref[2][j] - psi_hat - c.k1[j] * e_dot - c.k0[j] * e) / c.b0[j])
            psi.append(psi_hat)
        return volts, psi  # armature volts before the rails, and the psi_hat used (telemetry)
