-- Whether a read-only API key may read health data (issue 23): without it the key's DICOM is
-- pseudonymised (the pseudonym for the name, no birth date). Keys made before this migration had
-- the name and birth date; they lose them until re-created with `spinesweep apikey create --phi`.
ALTER TABLE api_keys ADD COLUMN phi INTEGER NOT NULL DEFAULT 0;
