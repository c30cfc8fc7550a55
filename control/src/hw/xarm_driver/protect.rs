//! Setting the arm's own protections at connect, and reading them back (lifecycle, not real-time).
//! The order is the SDK's names: `set_collision_sensitivity`, `set_reduced_max_tcp_speed`,
//! `set_reduced_tcp_boundary`, `set_fence_mode(True)`, `set_reduced_mode(True)` (the reduced
//! settings take effect when reduced mode is switched on), then `get_reduced_states`.

use super::*;
use crate::hw::xarm_safety::{reg as sreg, TcpBoundaryMm};

impl XArmDriver {
    /// Sets the protections of `cfg.protection` with the boundary of `cfg.workspace_m`, and checks
    /// what the arm reads back. Any refusal is a connect error naming the SDK's call.
    pub(super) fn set_protections(&mut self) -> Result<(), HardwareError> {
        let p = self.cfg.protection.clone();
        let (min_m, max_m) = self.cfg.workspace_m;
        let boundary = boundary_of_box(&min_m, &max_m).map_err(refused)?;
        let speed = p.reduced_max_tcp_speed_mm_s as f32;
        let mut limits = [0u8; 24];
        boundary.encode_limits(&mut limits);
        self.protect(
            "set_collision_sensitivity",
            sreg::SET_COLLIS_SENS,
            &[p.collision_sensitivity],
        )?;
        self.protect(
            "set_reduced_max_tcp_speed",
            sreg::SET_REDUCED_TRSV,
            &speed.to_le_bytes(),
        )?;
        self.protect("set_reduced_tcp_boundary", sreg::SET_LIMIT_XYZ, &limits)?;
        self.protect("set_fence_mode", sreg::SET_FENCE_ON, &[1])?;
        self.protect("set_reduced_mode", sreg::SET_REDUCED_MODE, &[1])?;
        let s = self.read_protections()?;
        let speed_ok = (s.tcp_speed_mm_s - speed).abs() <= 1e-3 * speed;
        if !(s.reduced_mode && s.fence_mode && s.boundary == boundary && speed_ok) {
            return Err(connect_err(format!(
                "the arm's protections read back as reduced mode {}, fence mode {}, boundary {}, \
                 TCP speed {} mm/s; set were on, on, {}, {speed} mm/s",
                s.reduced_mode,
                s.fence_mode,
                describe(&s.boundary),
                s.tcp_speed_mm_s,
                describe(&boundary),
            )));
        }
        Ok(())
    }

    /// `get_reduced_states` (register 53): the protections as the arm holds them now.
    pub fn read_protections(&mut self) -> Result<ReducedStates, HardwareError> {
        let (_, d) = self
            .request(sreg::GET_REDUCED_STATE, &[])
            .map_err(|e| connect_err(format!("get_reduced_states: {e}")))?;
        let s = ReducedStates::decode(&d)
            .map_err(|e| connect_err(format!("get_reduced_states: {e}")))?;
        self.protections = Some(s);
        Ok(s)
    }

    /// The protections as last read back (at `configure`, or by [`Self::read_protections`]);
    /// `None` when they are disabled.
    pub fn protections(&self) -> Option<&ReducedStates> {
        self.protections.as_ref()
    }

    /// One setter; a refusal (the invalid bit) or a lost reply is a connect error naming it.
    fn protect(&mut self, name: &str, register: u8, params: &[u8]) -> Result<(), HardwareError> {
        self.request(register, params).map(|_| ()).map_err(|e| {
            connect_err(format!(
                "{name}: {e}: the arm's protections are not set, so the driver does not connect"
            ))
        })
    }
}

fn describe(b: &TcpBoundaryMm) -> String {
    format!(
        "x {}..{} y {}..{} z {}..{} mm",
        b.min[0], b.max[0], b.min[1], b.max[1], b.min[2], b.max[2]
    )
}
