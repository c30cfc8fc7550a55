#!/usr/bin/env python3
"""Independent rebuild of the controller's inner QP with Pinocchio, solved with ProxQP.

Reads the controller's QP snapshots (JSON, `control::controller::QpSnapshot`, written by
`control/tests/qp_pinocchio.rs`): per state the control state (q, qd) and the data of the QP that do
not come from the model's dynamics (v*, W, a_n, bounds, mu, the sensed free-direction forces f_u, the
torque compensations' parameters). From the URDF and (q, qd) alone it computes with Pinocchio

    M      crba, symmetrised
    nle    nonLinearEffects (c + g, gravity -9.81 z)
    J_b    getFrameJacobian(probe, LOCAL): the body Jacobian, = Ad^T J of METHOD.md
    a_b    getFrameAcceleration(probe, LOCAL) after forwardKinematics(q, qd, 0): the derivative of
           the body twist at zero joint acceleration, = d/dt(Ad^T J) qd (the spatial acceleration,
           not the classical one)

and builds METHOD.md's QP from them (not from anything the controller computed):

    B_c, B_u   contact.rs's selection in the body frame: `normal` B_c = [-e_z],
               B_u = [e_x, e_y, e_wx, e_wy, e_wz]; `sticking` B_c = [e_x, e_y, -e_z],
               B_u = [e_wx, e_wy, e_wz] (the normal column is -e_z: f_c is the pressing force)
    J_c = B_c^T J_b, J_u = B_u^T J_b, Jdot_c qd = B_c^T a_b, Jdot_u qd = B_u^T a_b
    h      nle, plus in torque actuation the controller's two compensations (not dynamics):
           the nominal friction b_i qd_i + c_i tanh(qd_d,i / eps) (friction.rs, from the
           snapshot's parameters and the posture task's qd_d) and the disturbance observer's
           estimate (observer.rs, a filter state, taken as given)
    Gamma  = M^-1 (J_u^T f_u - h)
    A      = [[M^-1, M^-1 J_c^T], [J_u M^-1, J_u M^-1 J_c^T], [0, I]]
    b      = [Gamma; J_u Gamma + Jdot_u qd; 0]
    min |A u + b - v*|_W^2  s.t.  [J_c M^-1, J_c M^-1 J_c^T] u = a_n - Jdot_c qd - J_c Gamma,
           u_min <= u <= u_max, and for n_c = 3 the pyramid |f_x|, |f_y| <= mu/sqrt(2) f_n.

It is solved by ProxQP (proxsuite, through qpsolvers) to eps_abs 1e-11 (1e-10 or 1e-9 where it
cannot; P's condition number is about 1e7, its smallest eigenvalue about 0.2, so u is then accurate
to about 1e-9). Writes, per state, u, the joint accelerations of that u by Pinocchio's ABA
(tau + J_c^T f_c + J_u^T f_u - compensations), the joint accelerations of the controller's u by
ABA, u of the same QP written a second way (over [qdd; tau; f_c] with the plant
M qdd + h = tau + J_c^T f_c + J_u^T f_u and the contact J_c qdd + Jdot_c qd = a_n as equalities: no
M^-1, no A or b, so a slip in transcribing METHOD.md's A and b here shows as well), the
inequalities active at Pinocchio's solution, ProxQP's KKT residuals, P's extreme eigenvalues
(strict convexity: the minimiser is unique), and how far the controller's probe pose is from
Pinocchio's. The Rust test compares; this script exits 1 only when it cannot solve.
"""

import argparse
import json
import sys

import numpy as np
import pinocchio as pin
import qpsolvers

GRAVITY = np.array([0.0, 0.0, -9.81])
# Body-twist axes [v; w] with signs: (index, sign).
SELECTION = {
    "normal": ([(2, -1.0)], [(0, 1.0), (1, 1.0), (3, 1.0), (4, 1.0), (5, 1.0)]),
    "sticking": ([(0, 1.0), (1, 1.0), (2, -1.0)], [(3, 1.0), (4, 1.0), (5, 1.0)]),
}


def selection_matrix(axes):
    b = np.zeros((6, len(axes)))
    for k, (i, s) in enumerate(axes):
        b[i, k] = s
    return b


def pinocchio_terms(model, data, fid, q, qd):
    nv = model.nv
    m = pin.crba(model, data, q)
    m = np.triu(m) + np.triu(m, 1).T
    nle = pin.nonLinearEffects(model, data, q, qd).copy()
    pin.computeJointJacobians(model, data, q)
    pin.framesForwardKinematics(model, data, q)
    jb = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL).copy()
    pose = data.oMf[fid]
    r, p = pose.rotation.copy(), pose.translation.copy()
    pin.forwardKinematics(model, data, q, qd, np.zeros(nv))
    acc = pin.getFrameAcceleration(model, data, fid, pin.ReferenceFrame.LOCAL)
    ab = np.concatenate([acc.linear, acc.angular])
    return m, nle, jb, ab, r, p


def build_qp(s, m, nle, jb, ab):
    n, nc = s["n"], s["nc"]
    constrained, free = SELECTION[s["contact"]]
    assert len(constrained) == nc, (s["contact"], nc)
    bc, bu = selection_matrix(constrained), selection_matrix(free)
    jc, ju = bc.T @ jb, bu.T @ jb
    dc, du = bc.T @ ab, bu.T @ ab
    q, qd = np.array(s["q"]), np.array(s["qd"])
    h = nle.copy()
    if s["actuation"] == "torque":
        visc, coul = np.array(s["friction_viscous"]), np.array(s["friction_coulomb"])
        qd_d = np.array(s["qd_d"])
        h += visc * qd + coul * np.tanh(qd_d / s["friction_eps"])
        h += np.array(s["observer_torque"])
    fu = np.array(s["fu"])
    minv = np.linalg.inv(m)
    minv = 0.5 * (minv + minv.T)
    gamma = minv @ (ju.T @ fu - h)
    a = np.block(
        [
            [minv, minv @ jc.T],
            [ju @ minv, ju @ minv @ jc.T],
            [np.zeros((nc, n)), np.eye(nc)],
        ]
    )
    b = np.concatenate([gamma, ju @ gamma + du, np.zeros(nc)])
    w = np.diag(s["weights"])
    v_star = np.array(s["v_star"])
    p_mat = a.T @ w @ a
    p_mat = 0.5 * (p_mat + p_mat.T)
    c = a.T @ w @ (b - v_star)
    a_eq = np.hstack([jc @ minv, jc @ minv @ jc.T])
    b_eq = np.array(s["a_n"]) - dc - jc @ gamma
    g = h_in = None
    if nc == 3:
        k = s["mu"] / np.sqrt(2.0)
        g = np.zeros((4, n + 3))
        for r, (col, sign) in enumerate([(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)]):
            g[r, n + col] = sign
            g[r, n + 2] = -k
        h_in = np.zeros(4)
    lb, ub = np.array(s["u_min"]), np.array(s["u_max"])
    return dict(
        P=p_mat, c=c, A_eq=a_eq, b_eq=b_eq, G=g, h=h_in, lb=lb, ub=ub,
        jc=jc, ju=ju, dc=dc, du=du, fu=fu, h_total=h, comp=h - nle,
    )


def solve_dynamics_form(s, qp, m, eps):
    """The same QP written without M^-1: over x = [qdd; tau; f_c], the plant
    M qdd - tau - J_c^T f_c = J_u^T f_u - h and the contact J_c qdd = a_n - Jdot_c qd as equalities,
    the task rows qdd, J_u qdd + Jdot_u qd and f_c against v*. Returns u = [tau; f_c] or None."""
    n, nc = s["n"], s["nc"]
    jc, ju = qp["jc"], qp["ju"]
    nu = 6 - nc
    # Task rows as T x + t.
    t_mat = np.zeros((n + 6, 2 * n + nc))
    t_mat[:n, :n] = np.eye(n)
    t_mat[n : n + nu, :n] = ju
    t_mat[n + nu :, 2 * n :] = np.eye(nc)
    t_vec = np.concatenate([np.zeros(n), qp["du"], np.zeros(nc)])
    w = np.diag(s["weights"])
    v_star = np.array(s["v_star"])
    p_mat = t_mat.T @ w @ t_mat
    c = t_mat.T @ w @ (t_vec - v_star)
    a_eq = np.zeros((n + nc, 2 * n + nc))
    a_eq[:n, :n] = m
    a_eq[:n, n : 2 * n] = -np.eye(n)
    a_eq[:n, 2 * n :] = -jc.T
    a_eq[n:, :n] = jc
    b_eq = np.concatenate([ju.T @ qp["fu"] - qp["h_total"], np.array(s["a_n"]) - qp["dc"]])
    # Bounds on u only, as rows (qdd is free).
    sel = np.zeros((n + nc, 2 * n + nc))
    sel[:, n:] = np.eye(n + nc)
    g_rows = [sel, -sel]
    h_rows = [qp["ub"], -qp["lb"]]
    if qp["G"] is not None:
        g_rows.append(np.hstack([np.zeros((4, n)), qp["G"]]))
        h_rows.append(qp["h"])
    g, h = np.vstack(g_rows), np.concatenate(h_rows)
    # P is only semidefinite (tau has no cost of its own: the plant rows fix it from qdd and f_c);
    # ProxQP's proximal iterations need no more.
    problem = qpsolvers.Problem(p_mat, c, g, h, a_eq, b_eq)
    # Semidefinite and with many bounds active, ProxQP may need some 10^4 iterations here.
    sol = qpsolvers.solve_problem(problem, solver="proxqp", eps_abs=eps, eps_rel=0.0, max_iter=200000)
    if not sol.found or sol.x is None:
        return None
    return np.array(sol.x[n:])


def active_set(qp, u, n):
    """Names of the inequalities at their bound (slack below 1e-7 of the bound's size, or 1e-7)."""
    out = []
    for j, (lo, hi) in enumerate(zip(qp["lb"], qp["ub"])):
        name = f"tau{j}" if j < n else f"f{j - n}"
        tol = 1e-7 * max(1.0, abs(lo), abs(hi))
        if u[j] - lo <= tol:
            out.append(name + "_min")
        if hi - u[j] <= tol:
            out.append(name + "_max")
    if qp["G"] is not None:
        slack = qp["h"] - qp["G"] @ u
        for r, name in enumerate(["pyr+x", "pyr-x", "pyr+y", "pyr-y"]):
            if slack[r] <= 1e-7 * max(1.0, abs(u[n + 2])):
                out.append(name)
    return out


def kkt_residuals(qp, sol):
    """Stationarity, equality and inequality residuals of ProxQP's solution (absolute)."""
    u = sol.x
    r = qp["P"] @ u + qp["c"] + qp["A_eq"].T @ sol.y
    if qp["G"] is not None:
        r = r + qp["G"].T @ sol.z
    if sol.z_box is not None:
        r = r + sol.z_box
    eq = qp["A_eq"] @ u - qp["b_eq"]
    ineq = max(0.0, float(np.max(qp["lb"] - u)), float(np.max(u - qp["ub"])))
    if qp["G"] is not None:
        ineq = max(ineq, float(np.max(qp["G"] @ u - qp["h"])))
    return float(np.max(np.abs(r))), float(np.max(np.abs(eq))), ineq


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--urdf", required=True)
    ap.add_argument("--frame", default="probe")
    ap.add_argument("--snapshots", required=True, help="JSON list of QpSnapshot")
    ap.add_argument("--out", required=True, help="JSON list of results, one per snapshot")
    ap.add_argument("--eps", type=float, default=1e-11, help="ProxQP's eps_abs (first try)")
    args = ap.parse_args()

    model = pin.buildModelFromUrdf(args.urdf)
    model.gravity.linear = GRAVITY
    data = model.createData()
    if not model.existFrame(args.frame):
        print(f"check_qp_pinocchio: no frame '{args.frame}' in {args.urdf}")
        return 2
    fid = model.getFrameId(args.frame)
    with open(args.snapshots) as f:
        snapshots = json.load(f)

    results = []
    eps_worst = 0.0
    for i, s in enumerate(snapshots):
        if s["n"] != model.nv:
            print(f"check_qp_pinocchio: state {i}: n {s['n']} but Pinocchio has nv {model.nv}")
            return 2
        q, qd = np.array(s["q"]), np.array(s["qd"])
        m, nle, jb, ab, r, p = pinocchio_terms(model, data, fid, q, qd)
        qp = build_qp(s, m, nle, jb, ab)
        problem = qpsolvers.Problem(qp["P"], qp["c"], qp["G"], qp["h"], qp["A_eq"], qp["b_eq"], qp["lb"], qp["ub"])
        # The tightest tolerance ProxQP reaches on this problem (looser ones only if it must).
        for eps in (args.eps, 1e-10, 1e-9):
            sol = qpsolvers.solve_problem(problem, solver="proxqp", eps_abs=eps, eps_rel=0.0, max_iter=10000)
            if sol.found and sol.x is not None:
                break
        else:
            print(f"check_qp_pinocchio: state {i}: ProxQP found no solution ({sol.extras})")
            return 1
        eps_worst = max(eps_worst, eps)
        u = np.array(sol.x)
        n = s["n"]
        eig = np.linalg.eigvalsh(qp["P"])

        def joint_accel(uu):
            tau = uu[:n] + qp["jc"].T @ uu[n:] + qp["ju"].T @ qp["fu"] - qp["comp"]
            return pin.aba(model, data, q, qd, tau).copy()

        u_dyn = None
        for eps_dyn in (1e-9, 1e-8):
            u_dyn = solve_dynamics_form(s, qp, m, eps_dyn)
            if u_dyn is not None:
                break
        if u_dyn is None:
            print(f"check_qp_pinocchio: state {i}: ProxQP found no solution of the dynamics form")
            return 1
        stat, eq, ineq = kkt_residuals(qp, sol)
        r_rust = np.array(s["probe_rotation"])
        # The controller's u on this QP: its objective and how far it is from feasible (each row
        # relative to its size: |row| . |u| and the right-hand side, at least 1).
        u_r = np.array(s["u"])

        def objective(uu):
            return float(0.5 * uu @ qp["P"] @ uu + qp["c"] @ uu)

        eq_size = np.maximum(np.abs(qp["A_eq"]) @ np.abs(u_r) + np.abs(qp["b_eq"]), 1.0)
        eq_rust = float(np.max(np.abs(qp["A_eq"] @ u_r - qp["b_eq"]) / eq_size))
        ineq_rust = max(0.0, float(np.max((qp["lb"] - u_r) / np.maximum(np.abs(qp["lb"]), 1.0))),
                        float(np.max((u_r - qp["ub"]) / np.maximum(np.abs(qp["ub"]), 1.0))))
        if qp["G"] is not None:
            ineq_rust = max(ineq_rust, float(np.max(qp["G"] @ u_r - qp["h"])) / max(1.0, abs(u_r[n + 2])))
        results.append(
            {
                "u": u.tolist(),
                "u_dynamics_form": u_dyn.tolist(),
                "objective": objective(u),
                "objective_of_rust_u": objective(u_r),
                "equality_of_rust_u": eq_rust,
                "inequality_of_rust_u": ineq_rust,
                "qdd": joint_accel(u).tolist(),
                "qdd_of_rust_u": joint_accel(np.array(s["u"])).tolist(),
                "active": active_set(qp, u, n),
                # Strict convexity: P's extreme eigenvalues (a positive smallest one makes the
                # minimiser unique, so that u itself, not only the objective, can be compared).
                "p_eig_min": float(eig[0]),
                "p_eig_max": float(eig[-1]),
                "iterations": int(sol.extras["info"].iter),
                "stationarity": stat,
                "equality": eq,
                "inequality": ineq,
                "rotation_diff": float(np.max(np.abs(r_rust - r))),
                "position_diff": float(np.max(np.abs(np.array(s["probe_position"]) - p))),
            }
        )
    with open(args.out, "w") as f:
        json.dump(results, f)
    print(
        f"check_qp_pinocchio: {len(results)} QPs rebuilt with Pinocchio {pin.__version__} and solved by "
        f"ProxQP (qpsolvers {qpsolvers.__version__}, eps_abs at most {eps_worst:g})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
