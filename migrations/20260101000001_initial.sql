-- spinesweep's records: accounts, API keys, sessions, patients, scans with their state
-- transitions, the audit trail, downsampled telemetry and frames. Timestamps are UTC RFC 3339
-- text; session expiry is unix seconds.

CREATE TABLE users (
    id            INTEGER PRIMARY KEY,
    name          TEXT NOT NULL UNIQUE,
    role          TEXT NOT NULL CHECK (role IN ('admin', 'operator')),
    password_hash TEXT NOT NULL,
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE sessions (
    token_hash TEXT PRIMARY KEY,
    user_id    INTEGER NOT NULL REFERENCES users (id) ON DELETE CASCADE,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    expires_at INTEGER NOT NULL
);

CREATE TABLE api_keys (
    id         INTEGER PRIMARY KEY,
    name       TEXT NOT NULL UNIQUE,
    key_hash   TEXT NOT NULL UNIQUE,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    revoked_at TEXT
);

CREATE TABLE patients (
    id            INTEGER PRIMARY KEY,
    pseudonym     TEXT NOT NULL UNIQUE,
    name          TEXT NOT NULL,
    date_of_birth TEXT NOT NULL,
    sex           TEXT NOT NULL CHECK (sex IN ('female', 'male', 'other', 'unknown')),
    height_cm     REAL NOT NULL CHECK (height_cm BETWEEN 50 AND 250),
    weight_kg     REAL NOT NULL CHECK (weight_kg BETWEEN 10 AND 300),
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    updated_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE impedance_profiles (
    id         INTEGER PRIMARY KEY,
    name       TEXT NOT NULL UNIQUE,
    schedule   TEXT NOT NULL,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE scans (
    id                INTEGER PRIMARY KEY,
    patient_id        INTEGER NOT NULL REFERENCES patients (id),
    state             TEXT NOT NULL CHECK (state IN
                          ('created', 'running', 'completed', 'aborted', 'faulted', 'interrupted')),
    -- The setpoint used, the policy's proposal and, when they differ, the operator's reason.
    force_setpoint_n  REAL NOT NULL,
    force_policy_n    REAL NOT NULL,
    force_override    INTEGER NOT NULL DEFAULT 0,
    override_reason   TEXT,
    bmi               REAL NOT NULL,
    speed_mm_s        REAL NOT NULL,
    start_mm          REAL NOT NULL,
    length_mm         REAL,
    profile_id        INTEGER REFERENCES impedance_profiles (id),
    created_by        TEXT NOT NULL,
    created_at        TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    started_at        TEXT,
    ended_at          TEXT,
    -- Figures reported by the control thread when the scan ended (JSON).
    result            TEXT,
    -- Directory of the full-rate telemetry and the frames, relative to the data directory.
    files_dir         TEXT
);
CREATE INDEX scans_patient ON scans (patient_id);
CREATE INDEX scans_state ON scans (state);

-- Every state change of a scan: from, to, who, when, why.
CREATE TABLE scan_transitions (
    id         INTEGER PRIMARY KEY,
    scan_id    INTEGER NOT NULL REFERENCES scans (id),
    from_state TEXT,
    to_state   TEXT NOT NULL,
    actor      TEXT NOT NULL,
    reason     TEXT NOT NULL,
    at         TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX scan_transitions_scan ON scan_transitions (scan_id);

-- Who did what to which record, when.
CREATE TABLE audit (
    id          INTEGER PRIMARY KEY,
    at          TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    actor_kind  TEXT NOT NULL CHECK (actor_kind IN ('user', 'api_key', 'system', 'cli')),
    actor_id    INTEGER,
    actor_name  TEXT NOT NULL,
    action      TEXT NOT NULL,
    target_kind TEXT NOT NULL,
    target_id   INTEGER,
    detail      TEXT
);
CREATE INDEX audit_target ON audit (target_kind, target_id);

-- Telemetry downsampled to the live rate (50 Hz); the full rate is a file in the data directory.
CREATE TABLE telemetry (
    scan_id          INTEGER NOT NULL REFERENCES scans (id),
    seq              INTEGER NOT NULL,
    t                REAL NOT NULL,
    activity         TEXT NOT NULL,
    q                TEXT NOT NULL,
    position         TEXT NOT NULL,
    quaternion       TEXT NOT NULL,
    force_measured_n REAL NOT NULL,
    force_ref_n      REAL NOT NULL,
    lateral_offset_m REAL NOT NULL,
    progress         REAL NOT NULL,
    PRIMARY KEY (scan_id, seq)
);

-- Ultrasound frames of a scan: time, pose and detection; the image is a PNG file.
CREATE TABLE frames (
    scan_id    INTEGER NOT NULL REFERENCES scans (id),
    idx        INTEGER NOT NULL,
    t          REAL NOT NULL,
    position   TEXT NOT NULL,
    quaternion TEXT NOT NULL,
    offset_m   REAL,
    confident  INTEGER NOT NULL,
    file       TEXT,
    PRIMARY KEY (scan_id, idx)
);
