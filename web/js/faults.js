// What a fault code or a scan's end means for the operator: what happened and what the robot did.
// Codes are those of control::service (fault_code in telemetry): 0xAB an operator's abort, 0xF1
// a non-finite measurement, 0xF2 the QP, 0xF3 the force limit, 0xF4–0xF8 the loop's watchdog
// (sensor silent, sensor saturated, arm state stale, operator heartbeat, overruns), 0xF9 a target
// beyond a joint limit's margin or the workspace box (not sent), 0xFA the probe off the scan's
// back region, 0xFB the sensor not zeroed before contact, 0xFC a target beyond a joint's velocity or
// acceleration limit (not sent), 0xFD a panic in the control loop (the fallback backed the probe
// off), 0xFE the control thread stopped (shutdown; the probe backed off first), 0xD1/0xD2 a
// hardware link lost or invalid data, anything else the arm's own error code. The scan's
// transitions carry the values that triggered it.

/** What the controller's safe state does (config/default.toml, [controller.safe] defaults). */
export const SAFE_STATE =
  'The controller went to its safe state: it held the pose, ramped the pressing force to zero over 0.5 s, ' +
  'backed the probe off 20 mm along its axis at 20 mm/s, and is holding there.';

export function faultText(code) {
  switch (code) {
    case 0: return null;
    case 0xab: return 'The scan was aborted.';
    case 0xf1: return 'A joint position, velocity or force reading was not a finite number.';
    case 0xf2: return 'The controller\u2019s optimisation (QP) did not solve this tick.';
    case 0xf3: return 'The measured pressing force went above the configured maximum.';
    case 0xf4: return 'The force sensor sent no new sample for longer than its timeout (30 ms).';
    case 0xf5: return 'A force/torque axis read at the sensor\u2019s full scale (saturated).';
    case 0xf6: return 'The arm\u2019s state stopped being refreshed for longer than its timeout.';
    case 0xf7: return 'The console\u2019s heartbeat stopped: the operator\u2019s screen was closed, frozen or disconnected.';
    case 0xf8: return 'The control loop missed too many deadlines in a row.';
    case 0xf9: return 'A motion target was beyond a joint limit\u2019s margin or outside the workspace box; it was not sent.';
    case 0xfa: return 'The probe left the scan\u2019s region of the back (more than 60 mm across the spine\u2019s axis, or past the range).';
    case 0xfb: return 'The force sensor could not be zeroed in the air before contact (too few samples, or readings spread as if something touched the probe); the scan stopped before touching the back.';
    case 0xfc: return 'A motion target would have moved a joint faster than its velocity limit or accelerated it beyond the configured limit; it was not sent.';
    case 0xfd: return 'The control loop failed (a software panic). Its controller is no longer used: a fallback backed the probe off from the last measured pose and holds it there. Restart the service.';
    case 0xfe: return 'The control thread was stopped (server shutdown): the probe was backed off before it ended.';
    case 0xd1: return 'A hardware link (arm or force sensor) broke or timed out.';
    case 0xd2: return 'A device sent invalid data.';
    default: return `The arm reported error code ${code} (0x${code.toString(16)}).`;
  }
}

/** Banner content for a scan's end: { kind, title, text, robot }. */
export function endText(state, reason, faultCode) {
  switch (state) {
    case 'completed':
      return { kind: 'ok', title: 'Scan completed', text: reason || 'The sweep reached the end of its range.', robot: 'The force was ramped down and the probe lifted 3 cm off the back.' };
    case 'aborted':
      return { kind: 'warn', title: 'Scan aborted', text: reason || 'Aborted by the operator.', robot: SAFE_STATE };
    case 'faulted':
      return { kind: 'error', title: 'Scan stopped by a fault', text: [faultCode ? faultText(faultCode) : null, reason].filter(Boolean).join(' ') || 'The controller raised a fault.', robot: SAFE_STATE };
    case 'interrupted':
      return { kind: 'warn', title: 'Scan interrupted', text: reason || 'The server stopped while the scan was running; it was marked interrupted at the next start.', robot: 'The control thread stopped with the server: check the arm and the patient before anything else.' };
    default:
      return null;
  }
}

export const ACTIVITY = {
  idle: 'idle',
  transit: 'moving to the start point',
  zeroing: 'zeroing the force sensor',
  approach: 'approaching the skin',
  settle: 'ramping the force and settling',
  sweep: 'sweeping up the spine',
  lift: 'lifting off',
  safe: 'safe state (force ramped down, probe backed off)',
  demonstrate: 'manual mode: a demonstration is being recorded',
};
