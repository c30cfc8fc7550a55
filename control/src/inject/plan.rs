//! One scan's injections, prepared on the caller's thread ([`Plan::new`], [`Plan::wrap`]), and
//! what each did, read back once the scan has finished ([`Plan::reports`]).

use super::injecting::{Armed, Injecting};
use super::stuck::StuckDetector;
use super::{InjectKind, Injection};
use crate::controller::Fault;
use crate::service::{Backend, DetectionFilter, Operator, ScanResult, ABORT_CODE};
use std::sync::{Arc, Mutex};

/// What an injected fault did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct InjectionReport {
    pub kind: InjectKind,
    /// When it was due, s after the sweep began.
    pub t_s: f64,
    pub value: f64,
    /// Loop time from the fault's onset (for a heartbeat loss: from the moment the heartbeat was
    /// overdue) to the first tick in the safe state, ms; `None` if the loop did not stop.
    pub reaction_ms: Option<f64>,
    /// The largest pressing force from the onset on, N.
    pub peak_force_n: f64,
    /// How long the pressing force was above the force cap `f_cap` from the onset on, ms (loop
    /// time; the true force on the simulator, the measured one on hardware).
    pub above_cap_ms: f64,
    /// `faulted`, `aborted`, `survived` (the scan went on and ended by itself), `not reached` (the
    /// scan ended first), `unsupported` (this backend cannot make it), `already stopped`.
    pub outcome: &'static str,
    /// The fault the loop raised for it.
    pub fault: Option<Fault>,
}

/// One scan's injections: the hardware decorator, the detector filter, and their shared record.
pub struct Plan {
    injections: Vec<Injection>,
    /// What the decorator saw of each injection, copied out by it every cycle (`try_lock`: it
    /// never waits), read here once the scan is over.
    log: Arc<Mutex<Vec<Armed>>>,
    stuck: Option<Arc<StuckDetector>>,
    heartbeat_timeout_s: f64,
    force_cap_n: f64,
}

impl Plan {
    /// Prepare: `heartbeat_timeout_s` is the service's, `force_cap_n` the controller's `f_cap`
    /// (each report's `above_cap_ms` counts the time above it).
    pub fn new(injections: Vec<Injection>, heartbeat_timeout_s: f64, force_cap_n: f64) -> Self {
        let stuck = injections
            .iter()
            .find(|i| i.kind == InjectKind::DetectorStuck)
            .map(|i| Arc::new(StuckDetector::new(i.value / 1000.0)));
        let log = Arc::new(Mutex::new(
            injections.iter().map(|&i| Armed::new(i)).collect(),
        ));
        Self {
            injections,
            log,
            stuck,
            heartbeat_timeout_s,
            force_cap_n,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.injections.is_empty()
    }

    /// Whether the scan must ask for the operator's heartbeat: a heartbeat loss is injected (the
    /// decorator stands in for the console until the loss).
    pub fn needs_heartbeat(&self) -> bool {
        self.injections
            .iter()
            .any(|i| i.kind == InjectKind::HeartbeatLoss)
    }

    /// The filter of a stuck detector, for [`crate::service::ScanRequest::detection_filter`].
    pub fn detection_filter(&self) -> Option<Arc<dyn DetectionFilter>> {
        self.stuck.clone().map(|s| s as Arc<dyn DetectionFilter>)
    }

    /// The backend as the loop is to drive it: through the decorator when anything is injected.
    pub fn wrap(&self, hardware: Backend, operator: Operator) -> Backend {
        if self.is_empty() {
            return hardware;
        }
        Box::new(Injecting::new(
            hardware,
            &self.injections,
            operator,
            self.log.clone(),
            self.stuck.clone(),
            self.force_cap_n,
        ))
    }

    /// What each injection did in the scan that `result` records.
    pub fn reports(&self, result: &ScanResult) -> Vec<InjectionReport> {
        let armed: Vec<Armed> = match self.log.lock() {
            Ok(g) => g.clone(),
            Err(p) => p.into_inner().clone(),
        };
        armed.iter().map(|a| self.report(a, result)).collect()
    }

    fn report(&self, a: &Armed, result: &ScanResult) -> InjectionReport {
        // The first fault the loop raised after the onset is this injection's.
        let fault = match a.began {
            Some(b) if !a.safe_before => result.first_fault_from(b),
            _ => None,
        };
        // A heartbeat loss counts from the moment the heartbeat was overdue, once the loop saw it.
        let heartbeat_seen = a.began.is_some_and(|b| {
            result
                .faults
                .iter()
                .zip(&result.fault_times_s)
                .any(|(f, &t)| matches!(f, Fault::Heartbeat { .. }) && t >= b)
        });
        let origin = match a.inj.kind {
            InjectKind::HeartbeatLoss if heartbeat_seen => {
                Some(a.last_heartbeat_t + self.heartbeat_timeout_s)
            }
            _ => a.began,
        };
        let outcome = match (a.began, a.detected) {
            (None, _) => "not reached",
            _ if !a.supported => "unsupported",
            _ if a.safe_before => "already stopped",
            (Some(_), None) => "survived",
            (Some(_), Some(_)) => match fault {
                Some(Fault::External { code: ABORT_CODE }) => "aborted",
                _ => "faulted",
            },
        };
        InjectionReport {
            kind: a.inj.kind,
            t_s: a.inj.t_s,
            value: a.inj.value,
            reaction_ms: match (origin, a.detected) {
                (Some(o), Some(d)) if !a.safe_before => Some((d - o) * 1e3),
                _ => None,
            },
            peak_force_n: a.peak_n,
            above_cap_ms: a.above_cap_s * 1e3,
            outcome,
            fault,
        }
    }
}
