//! The robot service's loop allocates nothing per tick once a scan has started (issue 19): a whole
//! service cycle — the hardware read, the supervisor, the phase machine and the guidance with its
//! detections, the controller's tick, the records, the hand-off of frames to the caller (who
//! compounds them) and the telemetry — on the real-time thread, in servo and in torque actuation.
//!
//! The loop's thread is the service's own; the count is read on it by a decorator of the simulator
//! (its `read_arm` is the first call of each cycle that reaches the hardware), which adds the
//! thread's allocations since the last cycle to the activity the loop published for that cycle.
//!
//! The thread's first scan makes a few allocations once (measured: 3 in its first cycle, 2 at the
//! first wait for a frame, std's first use of per-thread state: the blocking receive's context);
//! they are bounded here. The second scan, sent by the command path as the server sends one, must
//! allocate nothing in any cycle.

mod common;

use common::alloc::allocations;
use control::hardware::{
    Actuation, Arm, ArmCommand, ArmState, CycleStatus, Disturbance, ForceSensor, Hand, Hardware,
    Truth, WrenchSample,
};
use control::model::RobotModel;
use control::phantom::Phantom;
use control::rt::Speed;
use control::service::{
    Activity, Backend, Operator, RobotService, ScanEnd, ScanRequest, ServiceConfig, ServiceEvent,
    TelemetryCursor,
};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

/// Every activity telemetry reports, in the order of its codes.
const ACTIVITIES: [Activity; 9] = Activity::ALL;

/// Cycles and allocations on the loop's thread, by the activity of the cycle.
#[derive(Default)]
struct Tally {
    cycles: [AtomicUsize; 9],
    allocations: [AtomicUsize; 9],
}

impl Tally {
    fn get(&self, a: Activity) -> (usize, usize) {
        let i = ACTIVITIES.iter().position(|&x| x == a).expect("known");
        (
            self.cycles[i].load(Ordering::Acquire),
            self.allocations[i].load(Ordering::Acquire),
        )
    }
}

/// The simulator, counting the loop thread's allocations cycle by cycle into the tally of the scan
/// under way (`tallies[scan]`, the scan being the id telemetry reports).
struct Counted {
    inner: Backend,
    telemetry: TelemetryCursor,
    tallies: Arc<[Tally; 2]>,
    /// The thread's count at the last cycle (`None` before the first).
    last: Option<usize>,
}

impl Hardware for Counted {
    fn arm(&mut self) -> &mut dyn Arm {
        self.inner.arm()
    }
    fn sensor(&mut self) -> &mut dyn ForceSensor {
        self.inner.sensor()
    }
    fn read_arm(&mut self, t: f64, state: &mut ArmState) -> CycleStatus {
        let now = allocations();
        // The latest sample is the cycle that just ended: its allocations were made since `last`.
        if let (Some(last), Some(s)) = (self.last, self.telemetry.latest()) {
            let i = ACTIVITIES
                .iter()
                .position(|&x| x == s.activity)
                .unwrap_or(0);
            // Between scans (and after the second) the cycles count toward the first.
            let tally = &self.tallies[usize::from(s.scan_id == Some(2))];
            tally.cycles[i].fetch_add(1, Ordering::AcqRel);
            tally.allocations[i].fetch_add(now - last, Ordering::AcqRel);
        }
        self.last = Some(now);
        self.inner.read_arm(t, state)
    }
    fn read_sensor(&mut self, t: f64, sample: &mut WrenchSample) -> CycleStatus {
        self.inner.read_sensor(t, sample)
    }
    fn write_arm(&mut self, t: f64, command: &ArmCommand) -> CycleStatus {
        self.inner.write_arm(t, command)
    }
    fn truth(&self) -> Option<Truth> {
        self.inner.truth()
    }
    fn disturb(&mut self, d: &Disturbance) -> bool {
        self.inner.disturb(d)
    }
    fn hand(&mut self) -> Option<&mut dyn Hand> {
        self.inner.hand()
    }
}

/// Drains the telemetry and the frames as `spinesweep scan` does until scan `id` ends.
fn drain_until_finished(svc: &RobotService, recorder: &mut TelemetryCursor, id: i64) {
    let start = Instant::now();
    let (mut frames, mut guiding) = (0usize, 0usize);
    let result = loop {
        assert!(start.elapsed() < Duration::from_secs(300), "no end");
        for _ in recorder.by_ref() {}
        match svc.wait_event(Duration::from_millis(5)) {
            Some(ServiceEvent::Frame(f)) => {
                frames += 1;
                guiding += usize::from(f.sweep && f.confident);
                svc.recycle(f.frame);
            }
            Some(ServiceEvent::ScanFinished(r)) => break r,
            _ => {}
        }
    };
    assert_eq!(result.scan_id, id);
    assert_eq!(result.end, ScanEnd::Completed, "{:?}", result.faults);
    // The scan did what the test names: it swept on detections and handed frames over.
    assert!(result.rows.len() > 50, "{} rows", result.rows.len());
    assert!(guiding >= 5, "{guiding} confident sweep frames of {frames}");
}

/// Two 20 mm scans of the straight phantom at 10 mm/s through one service; the tallies of the
/// loop's thread, scan by scan.
fn counted_scans(actuation: Actuation) -> Arc<[Tally; 2]> {
    let model =
        RobotModel::from_urdf_file(format!("{ROOT}/config/robots/xarm6.urdf")).expect("urdf");
    let phantom =
        Phantom::from_file(format!("{ROOT}/config/phantoms/straight.toml")).expect("phantom");
    let mut cfg = ServiceConfig::new(model, phantom, actuation);
    cfg.speed = Speed::Max;
    let request = |id| {
        let mut req = ScanRequest::new(id, 10.0);
        req.length_m = Some(0.02);
        req.speed_m_per_s = 0.01;
        req
    };
    let tallies: Arc<[Tally; 2]> = Arc::new(Default::default());
    let counted = tallies.clone();
    let wrap = move |inner: Backend, op: Operator| -> Backend {
        Box::new(Counted {
            inner,
            telemetry: op.subscribe(),
            tallies: counted,
            last: None,
        })
    };
    let svc =
        RobotService::start_with_scan_through(cfg, request(1), None, wrap).expect("scan starts");
    let mut recorder = svc.recorder();
    drain_until_finished(&svc, &mut recorder, 1);
    svc.start_scan(request(2), Duration::from_secs(5))
        .expect("the second scan starts");
    drain_until_finished(&svc, &mut recorder, 2);
    svc.shutdown().expect("the loop ends");
    tallies
}

fn describe(tally: &Tally) -> String {
    ACTIVITIES
        .iter()
        .map(|&a| {
            let (cycles, allocs) = tally.get(a);
            format!("{a:?} {allocs} in {cycles}")
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn check(actuation: Actuation) {
    let tallies = counted_scans(actuation);
    let (first, second) = (&tallies[0], &tallies[1]);
    eprintln!(
        "{actuation:?}, allocations in cycles: first scan {}",
        describe(first)
    );
    eprintln!(
        "{actuation:?}, allocations in cycles: second scan {}",
        describe(second)
    );
    let once: usize = ACTIVITIES.iter().map(|&a| first.get(a).1).sum();
    assert!(
        once <= 8,
        "{actuation:?}: {once} allocations in the first scan"
    );
    // Every phase of the second scan ran, and none allocated in any cycle.
    for a in [
        Activity::Transit,
        Activity::Zeroing,
        Activity::Approach,
        Activity::Settle,
        Activity::Sweep,
        Activity::Lift,
    ] {
        let (cycles, allocs) = second.get(a);
        assert!(cycles > 20, "{a:?}: only {cycles} cycles");
        assert_eq!(allocs, 0, "{actuation:?} {a:?}: {}", describe(second));
    }
}

#[test]
fn the_counter_counts_on_this_thread() {
    let before = allocations();
    drop(std::hint::black_box(Vec::<u64>::with_capacity(16)));
    assert_eq!(allocations() - before, 1);
}

#[test]
fn a_servo_scan_allocates_nothing_per_tick() {
    check(Actuation::Servo);
}

#[test]
fn a_torque_scan_allocates_nothing_per_tick() {
    check(Actuation::Torque);
}
