// What a fault code or a scan's end means for the operator: what happened and what the robot did.
// Codes are those of control::service (fault_code in telemetry): 0xAB an operator's abort, 0xF1
// a non-finite measurement, 0xF2 the QP, 0xF3 the force limit, anything else a hardware fault.

/** What the controller's safe state does (config/default.toml, [controller.safe] defaults). */
export const SAFE_STATE =
  'The controller went to its safe state: it held the pose, ramped the pressing force to zero over 0.5 s, ' +
  'backed the probe off 30 mm along its axis at 10 mm/s, and is holding there.';

export function faultText(code) {
  switch (code) {
    case 0: return null;
    case 0xab: return 'The scan was aborted.';
    case 0xf1: return 'A joint position, velocity or force reading was not a finite number.';
    case 0xf2: return 'The controller\u2019s optimisation (QP) did not solve this tick.';
    case 0xf3: return 'The measured pressing force went above the configured maximum.';
    default: return `The hardware reported fault code ${code} (0x${code.toString(16)}).`;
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
