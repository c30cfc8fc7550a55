//! spinesweep's control library: the robot model, the two-loop controller, learning, guidance, the
//! hardware traits with their backends, and the real-time loop. No async runtime lives here.
//!
//! Layers, each using only those below it (`tests/layers.rs` fails on any import cycle):
//! [`experiments`] (the paper's runs, `scan`, `demonstrate`) → [`inject`] (fault injection as a
//! hardware decorator) → [`service`] (the real-time thread: its `cycle.rs` is the loop's code,
//! `handle.rs` the caller's) → [`controller`], [`guidance`], [`demonstration`], [`recon`] →
//! [`sim`], [`hw`] (but `hw::config`, which opens the configured backend, sets the service's
//! watchdog) → [`hardware`], [`rt`], [`model`].

// Index loops mirror the subscripts of the equations they implement (`M_ij`, `J_kj q̇_j`); rewriting
// them as iterator chains would hide that correspondence.
#![allow(clippy::needless_range_loop)]
pub mod bounds;
pub mod controller;
pub mod demonstration;
pub mod detector;
pub mod experiments;
pub mod guidance;
pub mod hardware;
pub mod hw;
pub mod ik;
pub mod inject;
pub mod lfd;
pub mod model;
pub mod phantom;
pub mod recon;
pub mod rng;
pub mod rt;
pub mod service;
pub mod sim;
pub mod so3;
pub mod tool;
pub mod ultrasound;
