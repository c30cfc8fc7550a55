//! The rates of streamed servo targets: joint speed `(q_k − q_{k−1})/T` and acceleration
//! `(q̇_k − q̇_{k−1})/T` between targets written in consecutive periods, against each joint's URDF
//! velocity limit and `limits.joint_accel_max_rad_s2` (issue 20, requirement 7).

use control::hardware::MAX_JOINTS;
use control::model::RobotModel;

/// One entry per period: the servo target written then, `None` for anything else (the arm held),
/// which starts the differences again.
pub type Targets = [Option<[f64; MAX_JOINTS]>];

/// The largest joint speed and acceleration over `targets` as fractions of their limits. Panics
/// naming the first target beyond one (a relative slack of 1e-6 for rounding).
pub fn check_rates(
    model: &RobotModel,
    accel_max_rad_s2: f64,
    targets: &Targets,
    period_s: f64,
) -> (f64, f64) {
    let n = model.nv();
    let (mut v_max, mut a_max) = (0.0f64, 0.0f64);
    let mut last_v: Option<[f64; MAX_JOINTS]> = None;
    for (k, w) in targets.windows(2).enumerate() {
        let (Some(q0), Some(q1)) = (w[0], w[1]) else {
            last_v = None;
            continue;
        };
        let mut v = [0.0; MAX_JOINTS];
        for j in 0..n {
            v[j] = (q1[j] - q0[j]) / period_s;
            let limit = model.joints()[j].velocity;
            assert!(
                v[j].abs() <= limit * (1.0 + 1e-6),
                "target {}: joint {j} moves at {} rad/s (limit {limit})",
                k + 1,
                v[j]
            );
            v_max = v_max.max(v[j].abs() / limit);
            if let Some(lv) = last_v {
                let a = (v[j] - lv[j]) / period_s;
                assert!(
                    a.abs() <= accel_max_rad_s2 * (1.0 + 1e-6),
                    "target {}: joint {j} accelerates at {a} rad/s² (limit {accel_max_rad_s2})",
                    k + 1
                );
                a_max = a_max.max(a.abs() / accel_max_rad_s2);
            }
        }
        last_v = Some(v);
    }
    (v_max, a_max)
}
