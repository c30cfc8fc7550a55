-- Accounts an admin can disable and enable again (issue 23). A disabled account cannot sign in
-- and its sessions are deleted when it is disabled; its rows elsewhere (scans it created, its
-- sign-offs, the audit trail) stay as they are, so it is never deleted.
ALTER TABLE users ADD COLUMN disabled_at TEXT;
