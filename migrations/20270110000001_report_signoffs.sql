-- The clinician's sign-off of a scan's printed report (issue 23): who (a person's account, never an
-- API key), in which role, when, and what they attested. One per scan; it is also in the audit
-- trail. The account's name and role are copied so the record reads the same if the account is
-- later renamed or disabled.
CREATE TABLE report_signoffs (
    scan_id    INTEGER PRIMARY KEY REFERENCES scans (id),
    user_id    INTEGER NOT NULL REFERENCES users (id),
    user_name  TEXT NOT NULL,
    user_role  TEXT NOT NULL,
    statement  TEXT NOT NULL,
    signed_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
