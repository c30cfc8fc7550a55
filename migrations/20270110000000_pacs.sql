-- Sending a scan's results to the hospital's PACS by DICOM C-STORE (issue 23): one row per scan
-- whose results became ready while a `[pacs]` table was configured. The queue is this table, so a
-- send survives a restart: a row `queued` is sent when `next_attempt_at` (unix seconds) has come.
-- `failed` is final until an operator asks for a resend (which queues it again from attempt 0).
CREATE TABLE pacs_sends (
    scan_id         INTEGER PRIMARY KEY REFERENCES scans (id),
    state           TEXT NOT NULL CHECK (state IN ('queued', 'sent', 'failed')),
    attempts        INTEGER NOT NULL DEFAULT 0,
    last_error      TEXT,
    next_attempt_at REAL NOT NULL DEFAULT ((julianday('now') - 2440587.5) * 86400.0),
    -- The annotated image's and the structured report's series and instances (the coronal image's
    -- are in scan_results), drawn at the first attempt and kept, so that a resend stores the same
    -- instances again.
    annotated_series_uid TEXT,
    annotated_sop_uid    TEXT,
    sr_series_uid        TEXT,
    sr_sop_uid           TEXT,
    -- Where it went (`AE@host:port`) and when.
    destination     TEXT,
    sent_at         TEXT,
    created_at      TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    updated_at      TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX pacs_sends_due ON pacs_sends (state, next_attempt_at);
