// The server's REST API under /api/v1 (see /api/openapi.json): a thin fetch wrapper that turns the
// one error shape {"error": {"code", "message", "fields"?}} into ApiError.

export class ApiError extends Error {
  constructor(status, code, message, fields) {
    super(message);
    this.status = status;
    this.code = code;
    this.fields = fields || null;
  }
}

let onUnauthorized = () => {};
/** Called on any 401 (the session expired or was never there). */
export function setUnauthorizedHandler(fn) { onUnauthorized = fn; }

export async function request(method, path, body, { raw = false, quiet401 = false } = {}) {
  const opts = { method, headers: {}, credentials: 'same-origin' };
  if (body !== undefined) {
    opts.headers['Content-Type'] = 'application/json';
    opts.body = JSON.stringify(body);
  }
  let res;
  try {
    res = await fetch('/api/v1' + path, opts);
  } catch (e) {
    throw new ApiError(0, 'network', 'the server cannot be reached (' + e.message + ')');
  }
  if (res.status === 401 && !quiet401) onUnauthorized();
  if (!res.ok) {
    let code = 'http_' + res.status, message = res.statusText || ('HTTP ' + res.status), fields;
    try {
      const j = await res.json();
      if (j && j.error) ({ code, message, fields } = j.error);
    } catch { /* not JSON */ }
    throw new ApiError(res.status, code, message, fields);
  }
  if (raw) return res;
  if (res.status === 204) return null;
  const type = res.headers.get('content-type') || '';
  return type.includes('json') ? res.json() : res.text();
}

const q = (params) => {
  const s = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) if (v !== undefined && v !== null && v !== '') s.set(k, v);
  const t = s.toString();
  return t ? '?' + t : '';
};

export const api = {
  setupStatus: () => request('GET', '/setup'),
  setup: (token, name, password) => request('POST', '/setup', { token, name, password }),
  me: () => request('GET', '/session', undefined, { quiet401: true }),
  login: (name, password) => request('POST', '/session', { name, password }, { quiet401: true }),
  logout: () => request('DELETE', '/session'),

  patients: (params) => request('GET', '/patients' + q(params)),
  patient: (id) => request('GET', `/patients/${id}`),
  createPatient: (p) => request('POST', '/patients', p),
  updatePatient: (id, p) => request('PUT', `/patients/${id}`, p),
  forcePreview: (id, overrideN) => request('GET', `/patients/${id}/force-preview` + q({ override_n: overrideN })),
  forcePolicy: () => request('GET', '/force-policy'),
  progression: (id) => request('GET', `/patients/${id}/progression`),
  clinic: () => request('GET', '/clinic'),

  scans: (params) => request('GET', '/scans' + q(params)),
  scan: (id) => request('GET', `/scans/${id}`),
  createScan: (s) => request('POST', '/scans', s),
  startScan: (id) => request('POST', `/scans/${id}/start`),
  abortScan: (id, reason) => request('POST', `/scans/${id}/abort`, reason ? { reason } : {}),
  transitions: (id) => request('GET', `/scans/${id}/transitions`),
  scanPlan: (id) => request('GET', `/scans/${id}/plan`),
  robotScene: () => request('GET', '/robot/scene'),
  frames: (id, params) => request('GET', `/scans/${id}/frames` + q(params)),
  results: (id) => request('GET', `/scans/${id}/results`),
  pacsResend: (id) => request('POST', `/scans/${id}/pacs/resend`),
  signoff: (id) => request('GET', `/scans/${id}/report/signoff`),
  signReport: (id, statement) => request('POST', `/scans/${id}/report/signoff`, statement ? { statement } : {}),
  audit: (params) => request('GET', '/audit' + q(params)),

  users: () => request('GET', '/users'),
  createUser: (u) => request('POST', '/users', u),
  disableUser: (id) => request('POST', `/users/${id}/disable`),
  enableUser: (id) => request('POST', `/users/${id}/enable`),
  setUserPassword: (id, password) => request('PUT', `/users/${id}/password`, { password }),
  revokeUserSessions: (id) => request('DELETE', `/users/${id}/sessions`),
  changeOwnPassword: (current_password, password) => request('PUT', '/session/password', { current_password, password }),
  apiKeys: () => request('GET', '/api-keys'),
  createApiKey: (k) => request('POST', '/api-keys', k),
  revokeApiKey: (id) => request('DELETE', `/api-keys/${id}`),

  demonstrations: (params) => request('GET', '/demonstrations' + q(params)),
  demonstration: (id) => request('GET', `/demonstrations/${id}`),
  recordDemonstration: (d) => request('POST', '/demonstrations', d),
  stopDemonstration: (id) => request('POST', `/demonstrations/${id}/stop`),
  profiles: (params) => request('GET', '/profiles' + q(params)),
  profile: (id) => request('GET', `/profiles/${id}`),
  learnProfile: (p) => request('POST', '/profiles', p),
};

/** The paths the console can link to directly (downloads, images). */
export const urls = {
  telemetryCsv: (id) => `/api/v1/scans/${id}/telemetry.csv`,
  resultFile: (id, name) => `/api/v1/scans/${id}/${name}`,
  recordingMcap: (id) => `/api/v1/scans/${id}/recording.mcap`,
  reportHtml: (id) => `/api/v1/scans/${id}/report.html`,
  framePng: (id, index) => `/api/v1/scans/${id}/frames/${index}`,
  demonstrationCsv: (id) => `/api/v1/demonstrations/${id}/samples.csv`,
  scanLive: (id) => wsUrl(`/api/v1/scans/${id}/live`),
  robotLive: () => wsUrl('/api/v1/robot/live'),
  robotDescription: '/api/v1/robot/description',
};

function wsUrl(path) {
  const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
  return `${proto}//${location.host}${path}`;
}

/** Whether the server's OpenAPI document has a path (used to show what exists and what does not). */
let openapiPaths = null;
export async function serverPaths() {
  if (!openapiPaths) {
    try {
      const res = await fetch('/api/openapi.json');
      const doc = await res.json();
      openapiPaths = new Set(Object.keys(doc.paths || {}));
    } catch {
      openapiPaths = new Set();
    }
  }
  return openapiPaths;
}
