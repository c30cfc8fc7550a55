//! The plant as an [`Arm`]: lifecycle, and the cycle's `read` (which advances the physics) and
//! `write`.

use super::*;

impl Arm for Plant {
    fn configure(&mut self) -> Result<(), HardwareError> {
        Ok(())
    }

    /// Switches the arm's internal controller. Entering servo holds the current position; entering
    /// torque starts with gravity compensation until the first torque command.
    fn activate(&mut self, actuation: Actuation) -> Result<(), HardwareError> {
        self.actuation = actuation;
        self.servo.hold(self.q.as_slice());
        self.servo_integral = [0.0; MAX_JOINTS];
        self.torque_command = None;
        Ok(())
    }

    /// Leaves the arm holding its position on its servo.
    fn deactivate(&mut self) -> Result<(), HardwareError> {
        self.activate(Actuation::Servo)
    }

    fn joint_count(&self) -> usize {
        self.n
    }

    fn read(&mut self, t: f64, state: &mut ArmState) -> CycleStatus {
        if !t.is_finite() || t - self.time_s() > MAX_CATCH_UP_S {
            return CycleStatus::InvalidData;
        }
        if !self.advance_to(t) {
            return CycleStatus::InvalidData;
        }
        state.t = self.time_s();
        state.n = self.n;
        state.q[..self.n].copy_from_slice(self.q.as_slice());
        state.qd[..self.n].copy_from_slice(self.qd.as_slice());
        state.tau[..self.n].copy_from_slice(&self.tau_motor[..self.n]);
        CycleStatus::Ok
    }

    /// Stores the command. A command of the wrong kind for the active actuation is refused with
    /// [`crate::sim::ERR_COMMAND_MISMATCH`]; a wrong joint count or a non-finite value is `InvalidData`.
    fn write(&mut self, t: f64, command: &ArmCommand) -> CycleStatus {
        if self.faulted {
            return CycleStatus::InvalidData;
        }
        match (*command, self.actuation) {
            (ArmCommand::Hold, Actuation::Torque) => {
                self.torque_command = None;
                CycleStatus::Ok
            }
            (ArmCommand::Hold, _) => CycleStatus::Ok,
            (ArmCommand::Torque { n, tau }, Actuation::Torque) => {
                if n != self.n || !tau[..n].iter().all(|x| x.is_finite()) {
                    return CycleStatus::InvalidData;
                }
                self.torque_command = Some(tau);
                CycleStatus::Ok
            }
            (ArmCommand::Servo { n, q }, Actuation::Servo) => {
                if n != self.n || !t.is_finite() || !q[..n].iter().all(|x| x.is_finite()) {
                    return CycleStatus::InvalidData;
                }
                self.servo.push(t, self.servo_latency_s, &q[..n]);
                CycleStatus::Ok
            }
            _ => CycleStatus::DeviceError(crate::sim::ERR_COMMAND_MISMATCH),
        }
    }
}
