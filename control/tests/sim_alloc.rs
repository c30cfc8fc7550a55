//! The simulator's cycle (`Arm::read`, `Arm::write`, `ForceSensor::read`) runs on the real-time thread
//! and must not touch the heap once the simulator is built. A counting global allocator checks that,
//! in every actuation, in and out of contact, through FT300 samples and servo targets in flight.

use control::hardware::{Actuation, ArmCommand, ArmState, CycleStatus, Hardware, WrenchSample};
use control::model::{ModelData, RobotModel};
use control::sim::{ContactMaterial, FlatBoard, SimConfig, Simulator};
use nalgebra::{Vector3, Vector6};
use std::hint::black_box;

mod common;
use common::alloc::allocations;

const Q0: [f64; 6] = [0.0, -0.3, -1.0, 0.0, 1.3, 0.0];

#[test]
fn the_counter_counts() {
    // Without this the test below could pass vacuously.
    let before = allocations();
    let v: Vec<u64> = black_box(Vec::with_capacity(16));
    drop(black_box(v));
    assert_eq!(allocations() - before, 1);
}

#[test]
fn the_simulator_cycle_does_not_allocate() {
    let model = RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("config/robots/xarm6.urdf loads");
    // A board 1 mm ahead of the probe, so that the runs below go in and out of contact.
    let mut d = ModelData::new(&model);
    model.forward_kinematics(&mut d, &Q0);
    let pose = model.frame_pose(&d, model.frame_id("probe").expect("probe"));
    let z = pose.rotation * Vector3::z();
    let board = FlatBoard::new(
        pose.translation.vector + z * 0.001,
        -z,
        ContactMaterial::rigid_board(),
    )
    .expect("board");

    for actuation in [Actuation::Torque, Actuation::Servo, Actuation::Manual] {
        let mut sim = Simulator::new(
            &model,
            &SimConfig::default(),
            Box::new(board),
            &Q0,
            actuation,
            7,
        )
        .expect("simulator builds");
        sim.set_hand_wrench(Vector6::new(0.0, 0.0, -2.0, 0.0, 0.0, 0.0));
        let mut st = ArmState::new(6);
        let mut sample = WrenchSample::default();
        let period = actuation.period_s();
        let mut fresh = 0;
        let mut touched = false;
        let before = allocations();
        for k in 0..500 {
            let t = k as f64 * period;
            let hw: &mut dyn Hardware = &mut sim;
            assert_eq!(hw.arm().read(t, &mut st), CycleStatus::Ok);
            if hw.sensor().read(t, &mut sample) == CycleStatus::Ok {
                fresh += 1;
            }
            touched |= black_box(hw.truth()).is_some_and(|t| t.in_contact);
            let cmd = match actuation {
                Actuation::Torque => {
                    // Push toward the board for a while, then let go.
                    let mut tau = [0.0; 7];
                    tau[1] = if k < 250 { -14.0 } else { -12.0 };
                    tau[2] = -15.0;
                    tau[4] = -1.5;
                    ArmCommand::Torque { n: 6, tau }
                }
                Actuation::Servo => {
                    let mut q = [0.0; 7];
                    q[..6].copy_from_slice(&Q0);
                    q[1] += 0.02 * (t * 3.0).sin();
                    ArmCommand::Servo { n: 6, q }
                }
                Actuation::Manual => ArmCommand::Hold,
            };
            assert_eq!(hw.arm().write(t, black_box(&cmd)), CycleStatus::Ok);
        }
        let n = allocations() - before;
        assert_eq!(n, 0, "{actuation:?}: {n} allocation(s) in the cycle");
        assert!(
            fresh > 10,
            "{actuation:?}: the sensor produced samples ({fresh})"
        );
        assert!(touched, "{actuation:?}: the probe reached the board");
        let truth = sim.truth().expect("truth");
        assert!(truth.t > 0.4, "{actuation:?}: the simulation advanced");
    }
}
