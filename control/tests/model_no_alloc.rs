//! Once `RobotModel` and `ModelData` exist, the model's algorithms must not touch the heap: the
//! real-time thread calls them every tick. A counting global allocator checks that.

use control::model::{ModelData, RobotModel};
use nalgebra::{DMatrix, Vector6};
use std::hint::black_box;

mod common;
use common::alloc::allocations_in;

#[test]
fn the_counter_counts() {
    // Without this the test below could pass vacuously.
    let n = allocations_in(|| {
        let v: Vec<u64> = black_box(Vec::with_capacity(16));
        drop(black_box(v));
    });
    assert_eq!(n, 1);
}

#[test]
fn model_algorithms_do_not_allocate() {
    let model = RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("config/robots/xarm6.urdf loads");
    let mut d = ModelData::new(&model);
    let n = model.nv();
    let probe = model.frame_id("probe").expect("frame probe");
    let link3 = model.frame_id("link3").expect("frame link3");
    let mut jac = DMatrix::zeros(6, n);
    let wrench = Vector6::new(3.0, -2.0, 15.0, 0.2, -0.1, 0.05);
    let mut q = [0.1, -0.4, -0.9, 0.3, 0.7, -0.2];
    let qd = [0.5, -0.3, 0.8, -1.0, 0.6, 1.2];
    let qdd = [1.0, -2.0, 0.5, 3.0, -1.5, 2.0];
    let tau = [0.5, 20.0, 8.0, 0.3, 1.0, 0.1];

    let one = |name: &str, f: &mut dyn FnMut()| {
        let count = allocations_in(|| {
            for _ in 0..1000 {
                f();
            }
        });
        assert_eq!(count, 0, "{name} allocated {count} times in 1000 calls");
    };
    one("forward_kinematics", &mut || {
        model.forward_kinematics(&mut d, black_box(&q))
    });
    one("frame_pose", &mut || {
        black_box(model.frame_pose(&d, probe));
    });
    one("frame_jacobian", &mut || {
        model.frame_jacobian(&d, black_box(probe), &mut jac)
    });
    one("frame_jdot_qdot", &mut || {
        black_box(model.frame_jdot_qdot(&mut d, &q, black_box(&qd), probe));
    });
    one("crba", &mut || model.crba(&mut d, black_box(&q)));
    one("crba_after_fk", &mut || model.crba_after_fk(&mut d));
    one("rnea", &mut || model.rnea(&mut d, &q, &qd, black_box(&qdd)));
    one("nonlinear_effects", &mut || {
        model.nonlinear_effects(&mut d, &q, black_box(&qd))
    });
    one("gravity_torques", &mut || {
        model.gravity_torques(&mut d, black_box(&q))
    });
    one("forward_dynamics", &mut || {
        assert!(model.forward_dynamics(&mut d, &q, &qd, black_box(&tau), None));
    });
    one("forward_dynamics with a wrench", &mut || {
        assert!(model.forward_dynamics(&mut d, &q, &qd, &tau, Some((probe, black_box(&wrench)))));
    });
    one("compute_all", &mut || {
        model.compute_all(&mut d, &q, black_box(&qd), probe)
    });
    one("compute_all (link3)", &mut || {
        model.compute_all(&mut d, &q, black_box(&qd), link3)
    });

    // And everything interleaved, as a control tick would, with q changing.
    let count = allocations_in(|| {
        for k in 0..1000 {
            q[0] = 1e-3 * k as f64;
            model.compute_all(&mut d, &q, &qd, probe);
            model.gravity_torques(&mut d, &q);
            model.rnea(&mut d, &q, &qd, &qdd);
            assert!(model.forward_dynamics(&mut d, &q, &qd, &tau, Some((link3, &wrench))));
            model.frame_jacobian(&d, link3, &mut jac);
            black_box((d.jacobian(), d.mass_matrix(), d.nle(), d.qdd(), &jac));
        }
    });
    assert_eq!(count, 0, "a control tick's calls allocated {count} times");
}
