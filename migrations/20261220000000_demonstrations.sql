-- Demonstrations and impedance profiles (issue 8): a demonstration is recorded with the arm in
-- manual mode (on the simulator, the simulated expert's hand guides it); a profile is learned from
-- a set of them. Who recorded and who learned is also in the audit trail.
CREATE TABLE demonstrations (
    id          INTEGER PRIMARY KEY,
    state       TEXT NOT NULL CHECK (state IN ('recording', 'recorded', 'failed', 'interrupted')),
    -- The patient (or phantom) it was recorded on, if any.
    patient_id  INTEGER REFERENCES patients (id),
    -- What the simulated expert was asked: stroke length, pace, pressing force, seed.
    length_mm   REAL NOT NULL,
    speed_mm_s  REAL NOT NULL,
    force_n     REAL NOT NULL,
    seed        INTEGER NOT NULL,
    -- How it ended on the control thread: completed, stopped, faulted; and why.
    outcome     TEXT CHECK (outcome IN ('completed', 'stopped', 'faulted')),
    reason      TEXT,
    samples     INTEGER NOT NULL DEFAULT 0,
    duration_s  REAL,
    -- The record, `t,x,y,z,rx,ry,rz,fx,fy,fz` (the CSV `spinesweep learn` reads).
    csv         TEXT,
    -- The simulated expert's figures (JSON).
    figures     TEXT,
    recorded_by TEXT NOT NULL,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    ended_at    TEXT
);
CREATE INDEX demonstrations_state ON demonstrations (state);

-- What a profile was learned from, by whom, and the figures' data for the console's plots.
ALTER TABLE impedance_profiles ADD COLUMN learned_by TEXT;
ALTER TABLE impedance_profiles ADD COLUMN fit_ms REAL;
ALTER TABLE impedance_profiles ADD COLUMN plots TEXT;

CREATE TABLE profile_demonstrations (
    profile_id       INTEGER NOT NULL REFERENCES impedance_profiles (id),
    demonstration_id INTEGER NOT NULL REFERENCES demonstrations (id),
    PRIMARY KEY (profile_id, demonstration_id)
);
