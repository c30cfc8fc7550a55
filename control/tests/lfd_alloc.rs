//! Allocation checks of the learning code: EM allocates nothing inside its iterations (the count of
//! one fit does not grow with the number of iterations), and the schedule the controller reads each
//! tick (`gains_at`, `probe_gains_at`, `reference_gains`, `d_at_position`, GMR) allocates nothing at all. A counting global allocator
//! checks that.

use control::lfd::gmm::{EmConfig, Gmm};
use control::lfd::schedule::ScheduleInput;
use control::lfd::synth::{synthesize, SynthConfig};
use control::lfd::{learn, Channel, LearnConfig, Prepared};
use control::so3;
use nalgebra::Vector3;
use std::hint::black_box;

mod common;
use common::alloc::allocations_of as allocations;

#[test]
fn em_allocates_nothing_inside_its_iterations() {
    let demos = synthesize(&SynthConfig::default(), 1);
    let data = Prepared::new(&demos, &LearnConfig::default())
        .expect("prepare")
        .dataset(Channel::Position);
    for k in [1, 4, 6, 11] {
        let cfg = |max_iter| EmConfig {
            k,
            n_init: 1,
            tol: f64::MIN,
            max_iter,
            ..EmConfig::default()
        };
        let (few, (_, a)) = allocations(|| Gmm::fit(&data, &cfg(3)).expect("fit"));
        let (many, (_, b)) = allocations(|| Gmm::fit(&data, &cfg(60)).expect("fit"));
        assert_eq!((a.iterations, b.iterations), (3, 60));
        assert_eq!(
            few, many,
            "K = {k}: {few} allocations for 3 iterations, {many} for 60"
        );
    }
}

#[test]
fn the_schedule_allocates_nothing_per_tick() {
    let l = learn(
        &synthesize(&SynthConfig::default(), 2),
        &LearnConfig::default(),
    )
    .expect("learn");
    let s = &l.schedule;
    let r = so3::exp(&Vector3::new(3.0, 0.1, 0.0));
    let (n, _) = allocations(|| {
        for i in 0..1000 {
            let d = s.d_of_progress(i as f64 / 999.0);
            black_box(s.gains_at(d));
            black_box(s.probe_gains_at(d, &r));
            let p = s.position.at(d).mean;
            black_box(s.d_at_position(&p));
            black_box(s.reference_gains(ScheduleInput::Progress(0.5), &r));
        }
    });
    assert_eq!(n, 0);
}
