//! Whole experiments on the embedded simulator, driven by the real-time loop exactly as a clinical
//! run would be: they measure what the paper measured. They stand above the service
//! ([`crate::service`]): they use it, it never uses them.
pub mod board;
pub mod compliance;
pub mod demonstrate;
pub mod scan;
pub mod tissue;

pub use crate::service::io::{Watchdog, FAULT_DISCONNECTED, FAULT_INVALID_DATA};
