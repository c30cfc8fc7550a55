"""Drive `spinesweep emulate xarm` with UFACTORY's own Python SDK (xarm-python-sdk 1.18.4,
unmodified) and check that the arm moves and refuses as the real one does.

The SDK connects to fixed ports (XCONF.SocketConf: 502, 30002 rich reports, 30003) and prefers the
Unix socket /tmp/xarmcontroller_uds_<port> when that file exists (xarm/core/comm/socket_port.py).
Two passes, so that tests need neither root nor fixed TCP ports:
  uds: the virtual arm serves /tmp/xarmcontroller_uds_{502,30002,30003} only (no TCP); the SDK runs
       with every default, its rich report channel included (it refuses to start if another live
       server owns those sockets);
  tcp: the virtual arm listens on free loopback ports, and the script sets those port numbers in
       the SDK's configuration class (XCONF.SocketConf) before connecting: configuration, not a
       change to the SDK's code. The SDK picks its report parser by port number
       (ReportDataStructure.create), so this pass runs with enable_report=False and checks the
       command channel alone.

usage: drive_virtual_xarm.py --bin PATH/TO/spinesweep [--urdf PATH]
Prints one JSON object of figures; exits 1 with a message on the first failed check.
"""
import argparse
import json
import math
import os
import socket
import subprocess
import sys
import time


def fail(msg):
    print(f"drive_virtual_xarm: {msg}", file=sys.stderr)
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)


def start_emulator(binary, urdf, extra):
    cmd = [binary, "emulate", "xarm", "--json", "--duration", "120", "--urdf", urdf] + extra
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if not line:
        err = proc.stderr.read()
        fail(f"the emulator did not start: {' '.join(cmd)}\n{err}")
    return proc, json.loads(line)


def smoothstep(s):
    s = min(max(s, 0.0), 1.0)
    return s * s * (3 - 2 * s)


def drive(label, ports, expect_uds):
    from xarm.core.config.x_config import XCONF

    reports = ports is None
    if not reports:
        XCONF.SocketConf.TCP_CONTROL_PORT = ports["command"]
        XCONF.SocketConf.TCP_REPORT_REAL_PORT = ports["real"]
        XCONF.SocketConf.TCP_REPORT_RICH_PORT = ports["rich"]
    from xarm.wrapper import XArmAPI

    figures = {}
    # The SDK's own joint-limit check is turned off so that the virtual arm's refusal is what is
    # tested.
    arm = XArmAPI("127.0.0.1", is_radian=True, check_joint_limit=False, enable_report=reports)
    try:
        check(arm.connected, f"{label}: not connected")
        is_unix = arm._arm._stream.com.family == socket.AF_UNIX
        check(is_unix == expect_uds, f"{label}: unix socket used: {is_unix}, expected {expect_uds}")
        check(arm.version_number == (2, 3, 0), f"{label}: version {arm.version_number}")
        check(arm.axis == 6, f"{label}: axis {arm.axis}")

        check(arm.motion_enable(True) == 0, f"{label}: motion_enable")
        check(arm.set_mode(1) == 0, f"{label}: set_mode(1)")
        check(arm.set_state(0) == 0, f"{label}: set_state(0)")
        time.sleep(0.3)
        check(arm.get_state() == (0, 2), f"{label}: get_state {arm.get_state()} after set_state(0)")
        if reports:
            check(arm.state in (1, 2), f"{label}: report state {arm.state} after set_state(0)")
            check(arm.mode == 1, f"{label}: report mode {arm.mode} after set_mode(1)")
        code, q0 = arm.get_servo_angle()
        check(code == 0 and len(q0) == 7, f"{label}: get_servo_angle {code} {q0}")

        # A stream of set_servo_angle_j: joint 1 by 0.1 rad over 1 s at about 200 Hz.
        delta, secs, period = 0.1, 1.0, 0.005
        t0 = time.monotonic()
        k = 0
        codes = []
        while True:
            t = time.monotonic() - t0
            if t > secs + 0.2 or k > 2000:
                break
            q = list(q0)
            q[0] += delta * smoothstep(t / secs)
            codes.append(arm.set_servo_angle_j(q))
            k += 1
            time.sleep(max(0.0, t0 + k * period - time.monotonic()))
        check(all(c == 0 for c in codes), f"{label}: set_servo_angle_j codes {set(codes)}")
        time.sleep(0.3)
        code, q = arm.get_servo_angle()
        moved = q[0] - q0[0]
        check(code == 0 and abs(moved - delta) < 0.01, f"{label}: joint 1 moved {moved:.4f} rad, not {delta}")
        if reports:
            check(abs(arm.angles[0] - q[0]) < 0.01, f"{label}: report angle {arm.angles[0]} vs {q[0]}")
        figures["servo_targets"] = len(codes)
        figures["servo_moved_rad"] = moved

        code, states = arm.get_joint_states()
        check(code == 0 and len(states) == 3, f"{label}: get_joint_states {code}")
        pos, vel, eff = states
        check(all(len(x) == 7 for x in states), f"{label}: get_joint_states sizes")
        check(abs(pos[0] - q[0]) < 0.01, f"{label}: get_joint_states position {pos[0]} vs {q[0]}")
        check(any(abs(e) > 0.1 for e in eff[:6]), f"{label}: efforts {eff} (gravity must load some joint)")

        # Joint velocity mode: 0.2 rad/s on joint 1 for 0.5 s.
        check(arm.set_mode(4) == 0, f"{label}: set_mode(4)")
        check(arm.set_state(0) == 0, f"{label}: set_state(0) in mode 4")
        time.sleep(0.2)
        code, qa = arm.get_servo_angle()
        check(arm.vc_set_joint_velocity([0.2, 0, 0, 0, 0, 0], duration=0.5) == 0, f"{label}: vc_set_joint_velocity")
        time.sleep(1.0)
        code, qb = arm.get_servo_angle()
        vmoved = qb[0] - qa[0]
        check(abs(vmoved - 0.1) < 0.015, f"{label}: velocity mode moved {vmoved:.4f} rad, not 0.1")
        figures["velocity_moved_rad"] = vmoved

        code, ew = arm.get_err_warn_code()
        check(code == 0 and list(ew) == [0, 0], f"{label}: get_err_warn_code {code} {ew}")

        # Refusal: a servo target whose TCP is centimetres away (more than 10 mm) -> error 60.
        check(arm.set_mode(1) == 0 and arm.set_state(0) == 0, f"{label}: back to servo mode")
        time.sleep(0.2)
        code, q = arm.get_servo_angle()
        far = list(q)
        far[1] += 0.2
        arm.set_servo_angle_j(far)
        time.sleep(0.3)
        code, ew = arm.get_err_warn_code()
        check(ew[0] == 60, f"{label}: a 0.2 rad shoulder jump gave error {ew}, not 60")
        check(arm.get_state() == (0, 4), f"{label}: state {arm.get_state()} after the refusal, not 4")
        if reports:
            check(arm.state == 4, f"{label}: report state {arm.state} after the refusal, not 4")
        code, q2 = arm.get_servo_angle()
        check(abs(q2[1] - q[1]) < 0.01, f"{label}: the arm went to the refused target")
        check(arm.clean_error() == 0, f"{label}: clean_error")
        check(arm.motion_enable(True) == 0 and arm.set_state(0) == 0, f"{label}: restart after clean_error")
        time.sleep(0.2)

        # Refusal: beyond joint 3's limit (0.19 rad) -> error 23.
        over = list(q2)
        over[2] = 0.5
        arm.set_servo_angle_j(over)
        time.sleep(0.3)
        code, ew = arm.get_err_warn_code()
        check(ew[0] == 23, f"{label}: beyond the joint limit gave error {ew}, not 23")
        check(arm.clean_error() == 0, f"{label}: clean_error")
        check(arm.motion_enable(True) == 0 and arm.set_state(0) == 0, f"{label}: restart after clean_error")

        figures.update(protections(arm, label, reports))

        arm.emergency_stop()
        code, state = arm.get_state()
        check(code == 0 and state == 4, f"{label}: state {state} after emergency_stop")
        figures["emergency_stop_state"] = state
    finally:
        arm.disconnect()
    return figures


def protections(arm, label, reports):
    """The arm's own protections through the SDK's own setters and getters: the wire format checked
    independently of spinesweep's driver. Then a servo target beyond the boundary is refused with
    error 35 and the arm stops."""
    code, pose = arm.get_position()
    check(code == 0, f"{label}: get_position {code}")
    x, y, z = (int(round(v)) for v in pose[:3])
    # A box 3 mm around the TCP across the base's z axis (100 mm along it).
    boundary = [x + 3, x - 3, y + 3, y - 3, z + 100, z - 100]
    check(arm.set_reduced_max_tcp_speed(300) == 0, f"{label}: set_reduced_max_tcp_speed")
    check(arm.set_reduced_tcp_boundary(boundary) == 0, f"{label}: set_reduced_tcp_boundary")
    check(arm.set_fence_mode(True)[0] == 0, f"{label}: set_fence_mode")
    check(arm.set_reduced_mode(True) == 0, f"{label}: set_reduced_mode")
    code, on = arm.get_reduced_mode()
    check(code == 0 and on == 1, f"{label}: get_reduced_mode {code} {on}")
    code, states = arm.get_reduced_states()
    check(code == 0, f"{label}: get_reduced_states {code}")
    reduced_on, tcp_boundary, tcp_speed = states[0], states[1], states[2]
    fence_on = states[5]
    check(reduced_on == 1 and fence_on == 1, f"{label}: reduced {reduced_on}, fence {fence_on}")
    check(list(tcp_boundary) == boundary, f"{label}: boundary read back {tcp_boundary}, set {boundary}")
    check(abs(tcp_speed - 300) < 1e-3, f"{label}: TCP speed read back {tcp_speed}")
    # set_collision_sensitivity first waits for the arm's tasks (check_feedback, a register the
    # virtual arm does not implement: it answers with warning 13, so the code may be 2, "warning").
    code = arm.set_collision_sensitivity(4)
    check(code in (0, 2), f"{label}: set_collision_sensitivity {code}")
    if reports:
        time.sleep(0.5)  # the rich report (5 Hz) carries the sensitivity
        check(arm.collision_sensitivity == 4, f"{label}: collision sensitivity {arm.collision_sensitivity}")
    arm.clean_warn()
    # Joint 1 turned so that the TCP moves 6 mm across the base's z axis: under the 10 mm step
    # rule, out of the box.
    check(arm.set_mode(1) == 0 and arm.set_state(0) == 0, f"{label}: servo mode for the boundary")
    time.sleep(0.2)
    code, q = arm.get_servo_angle()
    out = list(q)
    out[0] += 6.0 / max(math.hypot(pose[0], pose[1]), 100.0)
    arm.set_servo_angle_j(out)
    time.sleep(0.3)
    code, ew = arm.get_err_warn_code()
    check(ew[0] == 35, f"{label}: a target beyond the boundary gave error {ew}, not 35")
    code, q2 = arm.get_servo_angle()
    check(abs(q2[0] - q[0]) < 0.005, f"{label}: the arm went to the refused target")
    check(arm.clean_error() == 0, f"{label}: clean_error after 35")
    check(arm.set_fence_mode(False)[0] == 0 and arm.set_reduced_mode(False) == 0, f"{label}: protections off")
    check(arm.motion_enable(True) == 0 and arm.set_state(0) == 0, f"{label}: restart after 35")
    return {"boundary_error": ew[0], "reduced_states_boundary": list(tcp_boundary)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--urdf", default="config/robots/xarm6.urdf")
    ap.add_argument("--pass", dest="which", choices=["tcp", "uds", "both"], default="both")
    a = ap.parse_args()
    out = {}
    if a.which in ("uds", "both"):
        names = [f"/tmp/xarmcontroller_uds_{p}" for p in (502, 30002, 30003)]
        extra = ["--uds-dir", "/tmp", "--no-tcp", "--command-port", "502", "--report-port", "30003",
                 "--rich-port", "30002"]
        proc, info = start_emulator(a.bin, a.urdf, extra)
        try:
            check(sorted(info["uds"]) == sorted(names), f"uds endpoints {info['uds']}")
            out["uds"] = drive("uds", None, expect_uds=True)
        finally:
            proc.terminate()
            proc.wait(timeout=10)
            for p in names:
                if os.path.exists(p):
                    os.remove(p)
    if a.which in ("tcp", "both"):
        proc, info = start_emulator(a.bin, a.urdf, ["--command-port", "0", "--report-port", "0", "--rich-port", "0"])
        try:
            ports = {"command": info["command_port"], "real": info["report_port"], "rich": info["rich_port"]}
            # Free ephemeral ports never have a stale /tmp socket of that name; make sure.
            for p in ports.values():
                check(not os.path.exists(f"/tmp/xarmcontroller_uds_{p}"), f"stale socket for port {p}")
            out["tcp"] = drive("tcp", ports, expect_uds=False)
        finally:
            proc.kill()
            proc.wait(timeout=10)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
