//! Opening the database: SQLite in WAL mode, migrations applied, scans left running by a previous
//! process marked interrupted.
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::SqlitePool;
use std::path::Path;
use std::time::Duration;

/// The migrations of `migrations/`, embedded at build time.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// Opens (creating if needed) the database file and applies the migrations.
pub async fn open(path: &Path) -> Result<SqlitePool, sqlx::Error> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(sqlx::Error::Io)?;
    }
    let opts = SqliteConnectOptions::new()
        .filename(path)
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        // WAL + NORMAL survives a process kill (only an OS crash can lose the last commits).
        .synchronous(SqliteSynchronous::Normal)
        .foreign_keys(true)
        .busy_timeout(Duration::from_secs(5));
    let pool = SqlitePoolOptions::new()
        .max_connections(8)
        .connect_with(opts)
        .await?;
    MIGRATOR.run(&pool).await?;
    Ok(pool)
}

/// Marks every demonstration still `recording` as `interrupted` (its record went with the
/// process), with an audit row each. Returns their ids.
pub async fn interrupt_recording_demonstrations(
    pool: &SqlitePool,
) -> Result<Vec<i64>, sqlx::Error> {
    let ids: Vec<i64> =
        sqlx::query_scalar("SELECT id FROM demonstrations WHERE state = 'recording'")
            .fetch_all(pool)
            .await?;
    for &id in &ids {
        let mut tx = pool.begin().await?;
        sqlx::query(
            "UPDATE demonstrations SET state = 'interrupted',
                reason = 'the server stopped while it was being recorded',
                ended_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?",
        )
        .bind(id)
        .execute(&mut *tx)
        .await?;
        crate::audit::record(
            &mut *tx,
            &crate::audit::Actor::system(),
            "interrupt",
            "demonstration",
            Some(id),
            None,
        )
        .await?;
        tx.commit().await?;
    }
    Ok(ids)
}

/// Marks every scan still `running` as `interrupted` (the process that ran it is gone), with a
/// transition and an audit row each. Returns their ids.
pub async fn interrupt_running_scans(pool: &SqlitePool) -> Result<Vec<i64>, sqlx::Error> {
    let ids: Vec<i64> = sqlx::query_scalar("SELECT id FROM scans WHERE state = 'running'")
        .fetch_all(pool)
        .await?;
    for &id in &ids {
        let mut tx = pool.begin().await?;
        crate::api::scans::transition(
            &mut tx,
            id,
            crate::api::scans::ScanState::Running,
            crate::api::scans::ScanState::Interrupted,
            "system",
            "the server stopped while the scan was running",
        )
        .await
        .map_err(|e| sqlx::Error::Protocol(e.to_string()))?;
        crate::audit::record(
            &mut *tx,
            &crate::audit::Actor::system(),
            "interrupt",
            "scan",
            Some(id),
            None,
        )
        .await?;
        tx.commit().await?;
    }
    Ok(ids)
}
