//! Real hardware backends and virtual devices that speak their wire protocols.
//!
//! - [`xarm_proto`], [`ft300_proto`]: pure codecs of the UFACTORY xArm's private TCP protocol and
//!   of the Robotiq FT300's Modbus RTU protocol and data stream (no I/O, no allocation).
//! - [`xarm_safety`]: the xArm's own protections (collision sensitivity, reduced TCP speed, the
//!   safety boundary): their registers, codecs and the `[hardware.xarm.protection]` table.
//! - [`slot`]: the lock-free single-slot exchange between a driver's I/O thread and the real-time
//!   thread.
//! - [`xarm_driver`]: the xArm as an [`crate::hardware::Arm`] (servo mode over TCP or Unix sockets).
//! - `xarm_emulator`: a virtual xArm around the embedded simulator that the driver and the
//!   vendor's Python SDK can connect to (cargo feature `emulators`, on by default).
//! - [`ft300_driver`]: the FT300 as a [`crate::hardware::ForceSensor`] over its serial line.
//! - `ft300_emulator`: a virtual FT300 on a pseudo-terminal (feature `emulators`).
//!
//! A build that drives only real hardware needs neither emulator:
//! `cargo build -p spinesweep-server --no-default-features` leaves them (and `spinesweep emulate`)
//! out.
//! - [`config`]: the `[hardware]` table that chooses the simulator or the real drivers.
//!
//! Every driver keeps its socket or serial I/O on a thread of its own; the real-time thread only
//! reads and writes [`slot::SeqSlot`]s, so `read`/`write` never block, allocate or panic.
//!
//! # Not yet wired
//! `spinesweep sim board` (and `scan`) still build the embedded [`crate::sim::Simulator`]
//! themselves: to run them through [`config::DriverHardware`], the experiment needs an entry point
//! that takes any [`crate::hardware::Hardware`] (run at `Speed::Realtime`), and its metrics need
//! the ground truth from the virtual arm (`xarm_emulator::XArmEmulator::status` gives it in
//! process), since real hardware has none. The `[hardware]` table also has to be accepted by the
//! commands' config-file structs, which refuse unknown tables today.

pub mod config;
pub mod ft300_driver;
#[cfg(feature = "emulators")]
pub mod ft300_emulator;
pub mod ft300_proto;
pub mod net;
pub mod slot;
pub mod xarm_driver;
#[cfg(feature = "emulators")]
pub mod xarm_emulator;
pub mod xarm_proto;
pub mod xarm_safety;
