//! `Controller::tick` runs on the real-time thread and must not touch the heap once the controller
//! is built: neither in torque nor in servo actuation, in the air, pressing on the board, sliding,
//! through a fault (a QP Clarabel finds infeasible, a NaN reading, a target outside the workspace
//! box) and in the safe state. Nor must
//! the simulator's `read`/`write` that the loop calls around it. A counting global allocator checks
//! that; on a failure it names the call and prints the backtrace of the first allocation.
//!
//! `unsafe_code` is denied workspace-wide; it is allowed in this file only because implementing
//! `GlobalAlloc` is unsafe by definition (its methods are `unsafe fn`s forwarding to `System`).
#![allow(unsafe_code)]

use control::controller::contact::ContactKind;
use control::controller::{
    Controller, ControllerConfig, Fault, Mode, NormalReference, Reference, TickReport,
};
use control::experiments::board::paper_rotation;
use control::hardware::{Actuation, ArmCommand, ArmState, Hardware, WrenchSample};
use control::model::RobotModel;
use control::sim::{ContactMaterial, FlatBoard, SimConfig, Simulator};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::alloc::{GlobalAlloc, Layout, System};
use std::backtrace::Backtrace;
use std::cell::{Cell, RefCell};
use std::hint::black_box;

/// Forwards to `System`, counting allocations (and reallocations) per thread, so that the test
/// harness and tests on other threads cannot disturb the count. While `TRACE` is set, every counted
/// allocation is also attributed from its backtrace: to Clarabel's solve timers, or to anything
/// else (whose first backtrace is kept). Capturing allocates; those allocations are not counted.
struct Counting;

thread_local! {
    // Const-initialised: touching them does not allocate.
    static COUNT: Cell<usize> = const { Cell::new(0) };
    static TRACE: Cell<bool> = const { Cell::new(false) };
    static CAPTURING: Cell<bool> = const { Cell::new(false) };
    static CLARABEL_TIMERS: Cell<usize> = const { Cell::new(0) };
    static OTHER: Cell<usize> = const { Cell::new(0) };
    static FIRST_OTHER: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// Where Clarabel's per-solve allocations come from (clarabel 0.11: `DefaultInfo::reset` calls
/// `Timers::reset_timer("solve")`, whose `InnerTimer::reset` clears the nested timer maps, which
/// `SubTimersMap::start_subtimer` then re-creates, allocating, on every solve).
const CLARABEL_TIMERS_FRAME: &str = "clarabel::timers::timers::";

fn note(size: usize) {
    if CAPTURING.with(Cell::get) {
        return;
    }
    COUNT.with(|c| c.set(c.get() + 1));
    if TRACE.with(Cell::get) {
        CAPTURING.with(|c| c.set(true));
        let text = Backtrace::force_capture().to_string();
        if text.contains(CLARABEL_TIMERS_FRAME) {
            CLARABEL_TIMERS.with(|c| c.set(c.get() + 1));
        } else {
            OTHER.with(|c| c.set(c.get() + 1));
            FIRST_OTHER.with(|f| {
                let mut f = f.borrow_mut();
                if f.is_none() {
                    *f = Some(format!("an allocation of {size} bytes at\n{text}"));
                }
            });
        }
        CAPTURING.with(|c| c.set(false));
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations per kind of call, and their attribution.
#[derive(Default)]
struct Tally {
    arm_read: usize,
    sensor_read: usize,
    tick: usize,
    arm_write: usize,
    calls: usize,
    clarabel_timers: usize,
    other: usize,
    first_other: Option<String>,
}

impl Tally {
    /// Runs `f`, adding its allocations to `slot` and attributing them.
    fn count<R>(&mut self, slot: fn(&mut Tally) -> &mut usize, f: impl FnOnce() -> R) -> R {
        let (c0, o0) = (CLARABEL_TIMERS.with(Cell::get), OTHER.with(Cell::get));
        TRACE.with(|t| t.set(true));
        let before = COUNT.with(Cell::get);
        let r = f();
        let n = COUNT.with(Cell::get) - before;
        TRACE.with(|t| t.set(false));
        self.clarabel_timers += CLARABEL_TIMERS.with(Cell::get) - c0;
        self.other += OTHER.with(Cell::get) - o0;
        if self.first_other.is_none() {
            self.first_other = FIRST_OTHER.with(|x| x.borrow_mut().take());
        }
        *slot(self) += n;
        r
    }

    fn total(&self) -> usize {
        self.arm_read + self.sensor_read + self.tick + self.arm_write
    }

    fn describe(&self) -> String {
        format!(
            "{} allocations in {} cycles (Arm::read {}, ForceSensor::read {}, Controller::tick {}, \
             Arm::write {}; {} in Clarabel's solve timers, {} elsewhere)",
            self.total(),
            self.calls,
            self.arm_read,
            self.sensor_read,
            self.tick,
            self.arm_write,
            self.clarabel_timers,
            self.other
        )
    }

    /// Nothing at all allocated.
    fn assert_none(&self, what: &str) {
        assert!(
            self.total() == 0,
            "{what}: {}\n{}",
            self.describe(),
            self.first_other.as_deref().unwrap_or("")
        );
    }

    /// Nothing allocated but by Clarabel's timers inside the QP solve (see `CLARABEL_TIMERS_FRAME`).
    fn assert_none_but_clarabel(&self, what: &str) {
        assert!(
            self.other == 0 && self.arm_read + self.sensor_read + self.arm_write == 0,
            "{what}: {}\n{}",
            self.describe(),
            self.first_other.as_deref().unwrap_or("")
        );
        assert_eq!(
            self.clarabel_timers + self.other,
            self.total(),
            "{what}: attribution"
        );
    }
}

const BOARD_X: f64 = 0.45;

fn start_pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(BOARD_X - 0.004, 0.0, 0.3),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(paper_rotation())),
    )
}

struct Rig {
    sim: Simulator,
    ctrl: Controller,
    arm: ArmState,
    ft: WrenchSample,
    cmd: ArmCommand,
    k: u64,
    period: f64,
}

impl Rig {
    fn new(actuation: Actuation, cfg: ControllerConfig) -> Self {
        let model = RobotModel::from_urdf_file(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/robots/xarm6.urdf"
        ))
        .expect("config/robots/xarm6.urdf loads");
        let probe = model.frame_id("probe").expect("probe");
        let q0 = control::ik::solve(
            &model,
            probe,
            &start_pose(),
            &[0.0, -0.3, -1.2, 0.0, 1.5, 0.0],
        )
        .expect("reachable");
        let board = FlatBoard::new(
            Vector3::new(BOARD_X, 0.0, 0.0),
            -Vector3::x(),
            ContactMaterial::rigid_board(),
        )
        .expect("board");
        let sim = Simulator::new(
            &model,
            &SimConfig::default(),
            Box::new(board),
            &q0,
            actuation,
            5,
        )
        .expect("sim");
        let mut ctrl = Controller::new(model.clone(), cfg, actuation, &q0).expect("controller");
        ctrl.set_posture(&q0);
        Self {
            sim,
            ctrl,
            arm: ArmState::new(model.nv()),
            ft: WrenchSample::default(),
            cmd: ArmCommand::Hold,
            k: 0,
            period: actuation.period_s(),
        }
    }

    fn t(&self) -> f64 {
        self.k as f64 * self.period
    }

    /// One cycle as the loop runs it, each call counted in `tally`; `corrupt` may alter the readings.
    fn cycle(
        &mut self,
        reference: &Reference,
        tally: &mut Tally,
        corrupt: fn(&mut ArmState),
    ) -> TickReport {
        let t = self.t();
        let (sim, arm, ft, ctrl, cmd) = (
            &mut self.sim,
            &mut self.arm,
            &mut self.ft,
            &mut self.ctrl,
            &mut self.cmd,
        );
        tally.count(|t| &mut t.arm_read, || black_box(sim.arm().read(t, arm)));
        tally.count(
            |t| &mut t.sensor_read,
            || black_box(sim.sensor().read(t, ft)),
        );
        let mut seen = *arm;
        corrupt(&mut seen);
        let report = tally.count(
            |t| &mut t.tick,
            || black_box(ctrl.tick(t, &seen, ft, reference, cmd)),
        );
        tally.count(|t| &mut t.arm_write, || black_box(sim.arm().write(t, cmd)));
        tally.calls += 1;
        self.k += 1;
        report
    }
}

fn untouched(_: &mut ArmState) {}

/// The whole sequence: zeroing, the approach, pressing, sliding, then a fault of the given kind and
/// the safe state. The first 50 cycles are the warm-up (allocations there are not counted against
/// the controller: nothing should need them, but the first use of a code path may, e.g. lazily
/// initialised statics in the standard library); everything after is checked.
fn run_sequence(actuation: Actuation, cfg: ControllerConfig, fault: &str, strict: bool) {
    run_sequence_with(actuation, cfg, fault, strict, false);
}

/// [`run_sequence`]; with `learned`, the sliding carries time-varying full gain matrices in
/// `Reference.gains`, as a learned profile's (in servo actuation: the compliance's path).
fn run_sequence_with(
    actuation: Actuation,
    cfg: ControllerConfig,
    fault: &str,
    strict: bool,
    learned: bool,
) {
    let label = format!("{actuation:?} {:?} {fault}", cfg.contact);
    let mut rig = Rig::new(actuation, cfg);
    let mut warm = Tally::default();
    let mut air = Tally::default();
    let mut board = Tally::default();
    let mut fault_tick = Tally::default();
    let mut safe = Tally::default();
    let mut reference = Reference::hold(&start_pose());
    let p0 = reference.position;
    reference.zero_sensor = true;
    for _ in 0..50 {
        rig.cycle(&reference, &mut warm, untouched);
    }
    while rig.t() < 0.3 {
        rig.cycle(&reference, &mut air, untouched);
    }
    reference.zero_sensor = false;
    reference.normal = NormalReference::Velocity {
        speed_m_per_s: 0.01,
    };
    loop {
        let r = rig.cycle(&reference, &mut air, untouched);
        assert_eq!(r.mode, Mode::Running, "{label}: {:?}", r.fault);
        if r.measured_force_n > 1.0 {
            break;
        }
        assert!(rig.t() < 2.0, "{label}: no contact");
    }
    let t_touch = rig.t();
    while rig.t() < t_touch + 1.5 {
        let tau = rig.t() - t_touch;
        let s = (tau / 0.5).min(1.0);
        reference.normal = NormalReference::Force {
            force_n: 1.0 + 14.0 * s * s * (3.0 - 2.0 * s),
            rate_n_per_s: 14.0 * 6.0 * s * (1.0 - s) / 0.5,
        };
        if tau > 1.0 {
            reference.position = p0 + Vector3::z() * 0.05 * (tau - 1.0);
            reference.velocity = Vector3::z() * 0.05;
            if learned {
                let k = 500.0 + 400.0 * (tau * 7.0).sin();
                let m = nalgebra::Matrix3::new(k, 50.0, 0.0, 50.0, 0.8 * k, 20.0, 0.0, 20.0, k);
                reference.gains = Some(control::controller::TaskGains {
                    ku_p: m,
                    ku_d: nalgebra::Matrix3::identity() * 40.0,
                    kr_p: m * 0.9,
                    kr_d: nalgebra::Matrix3::identity() * 40.0,
                });
            }
        }
        let r = rig.cycle(&reference, &mut board, untouched);
        assert_eq!(r.mode, Mode::Running, "{label}: {:?}", r.fault);
    }
    let solving = |t: &Tally, what: &str| {
        if strict {
            t.assert_none(what)
        } else {
            t.assert_none_but_clarabel(what)
        }
    };
    solving(&air, &format!("{label}: in the air"));
    solving(&board, &format!("{label}: on the board"));
    let r = match fault {
        "infeasible" => {
            // Far beyond what the joints can give: Clarabel reports primal infeasibility.
            reference.normal = NormalReference::Velocity {
                speed_m_per_s: 50.0,
            };
            rig.cycle(&reference, &mut fault_tick, untouched)
        }
        "nan" => rig.cycle(&reference, &mut fault_tick, |arm| arm.q[2] = f64::NAN),
        "workspace" => loop {
            // The reference climbs on until the top of the box (set by the caller) ends it.
            let tau = rig.t() - t_touch;
            reference.position = p0 + Vector3::z() * 0.05 * (tau - 1.0);
            let r = rig.cycle(&reference, &mut fault_tick, untouched);
            if r.mode == Mode::Safe {
                assert!(
                    matches!(r.fault, Some(Fault::Workspace { axis: 2, .. })),
                    "{label}: {r:?}"
                );
                break r;
            }
            assert!(
                rig.t() < t_touch + 4.0,
                "{label}: never reached the box's top"
            );
        },
        _ => {
            let t = rig.t();
            let f = rig.ctrl.enter_safe_state(t, Fault::External { code: 9 });
            assert_eq!(f, Fault::External { code: 9 });
            rig.cycle(&reference, &mut fault_tick, untouched)
        }
    };
    assert_eq!(r.mode, Mode::Safe, "{label}: {r:?}");
    if fault == "infeasible" || fault == "workspace" {
        // The failing solve itself (and the solves on the way to the box's top).
        solving(&fault_tick, &format!("{label}: the fault's tick"));
    } else {
        fault_tick.assert_none(&format!("{label}: the fault's tick"));
    }
    let t_fault = rig.t();
    while rig.t() < t_fault + 1.5 {
        let r = rig.cycle(&reference, &mut safe, untouched);
        assert_eq!(r.mode, Mode::Safe);
    }
    assert!(!matches!(rig.cmd, ArmCommand::Hold), "{label}");
    safe.assert_none(&format!("{label}: in the safe state"));
    eprintln!(
        "{label}: air: {}; board: {}; fault tick: {}; safe state: {}",
        air.describe(),
        board.describe(),
        fault_tick.describe(),
        safe.describe()
    );
}

#[test]
fn the_counter_counts_and_attributes() {
    // Without this the tests below could pass vacuously.
    let mut tally = Tally::default();
    tally.count(
        |t| &mut t.tick,
        || {
            let v: Vec<u64> = black_box(Vec::with_capacity(16));
            drop(black_box(v));
        },
    );
    assert_eq!(tally.tick, 1);
    assert_eq!((tally.other, tally.clarabel_timers), (1, 0));
    let first = tally.first_other.expect("a backtrace of the allocation");
    assert!(first.starts_with("an allocation of 128 bytes"), "{first}");
    assert!(
        first.contains("the_counter_counts_and_attributes"),
        "{first}"
    );
}

#[test]
fn torque_ticks_do_not_allocate() {
    run_sequence(
        Actuation::Torque,
        ControllerConfig::default(),
        "infeasible",
        false,
    );
}

#[test]
fn servo_ticks_with_learned_gains_do_not_allocate() {
    run_sequence_with(
        Actuation::Servo,
        ControllerConfig::default(),
        "infeasible",
        false,
        true,
    );
}

#[test]
fn servo_ticks_do_not_allocate() {
    run_sequence(
        Actuation::Servo,
        ControllerConfig::default(),
        "infeasible",
        false,
    );
}

#[test]
fn ticks_through_a_nan_reading_do_not_allocate() {
    run_sequence(Actuation::Torque, ControllerConfig::default(), "nan", false);
    run_sequence(Actuation::Servo, ControllerConfig::default(), "nan", false);
}

#[test]
fn ticks_through_a_workspace_fault_do_not_allocate() {
    // The sliding ends at z ≈ 0.325 m; the box's top just above it.
    let mut cfg = ControllerConfig::default();
    cfg.limits.workspace_max_m[2] = 0.33;
    run_sequence(Actuation::Servo, cfg.clone(), "workspace", false);
    run_sequence(Actuation::Torque, cfg, "workspace", false);
}

#[test]
fn ticks_through_an_external_fault_do_not_allocate() {
    run_sequence(
        Actuation::Torque,
        ControllerConfig::default(),
        "external",
        false,
    );
    run_sequence(
        Actuation::Servo,
        ControllerConfig::default(),
        "external",
        false,
    );
}

#[test]
fn sticking_contact_ticks_do_not_allocate() {
    let cfg = ControllerConfig {
        contact: ContactKind::Sticking,
        ..Default::default()
    };
    run_sequence(Actuation::Torque, cfg.clone(), "infeasible", false);
    run_sequence(Actuation::Servo, cfg, "external", false);
}

/// The real requirement: no allocation at all in a running tick, Clarabel's solve included
/// (its per-solve timer allocation is kept away by `Qp::keep_solver_timers`).
#[test]
fn running_ticks_allocate_nothing_at_all() {
    run_sequence(
        Actuation::Torque,
        ControllerConfig::default(),
        "external",
        true,
    );
    run_sequence(
        Actuation::Servo,
        ControllerConfig::default(),
        "external",
        true,
    );
}
