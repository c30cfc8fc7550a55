-- A scan's results (issue 8, "Results"; issue 6): the sweep's frames compounded into a volume as
-- they arrive, then the coronal image, the annotated image and the measured curves. One row per
-- scan, 'pending' from its first sweep frame until the reconstruction is written.
CREATE TABLE scan_results (
    scan_id          INTEGER PRIMARY KEY REFERENCES scans (id),
    status           TEXT NOT NULL CHECK (status IN ('pending', 'ready', 'failed')),
    -- Why it failed (failed only).
    reason           TEXT,
    -- The measured curves, JSON `[{kind, apex, angle_deg, side, lower_end, upper_end}]`.
    curves           TEXT,
    -- Grid size `[nx, ny, nz]` (JSON) and voxel edge, mm.
    voxels           TEXT,
    voxel_mm         REAL,
    -- Sweep frames compounded, frames missing from the sweep (index gaps), pixels off the grid.
    frames           INTEGER NOT NULL DEFAULT 0,
    frames_missing   INTEGER NOT NULL DEFAULT 0,
    pixels_outside   INTEGER NOT NULL DEFAULT 0,
    vertebrae_found  INTEGER,
    -- Files relative to the data directory.
    coronal_png      TEXT,
    annotated_png    TEXT,
    volume_mha       TEXT,
    -- Wall time of the compounding of all frames (spread over the sweep), of the end step (hole
    -- filling, projection, measurement) and from the scan's end to the files written, s.
    compound_s       REAL,
    finish_s         REAL,
    ready_after_end_s REAL,
    -- DICOM UIDs of the coronal image, fixed at the first export so that every export of the
    -- scan is the same instance.
    study_uid        TEXT,
    series_uid       TEXT,
    sop_uid          TEXT,
    created_at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    updated_at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
