//! The audit trail: who did what to which record, when. Append-only (triggers refuse UPDATE and
//! DELETE) and hash-chained ([`record`], [`verify`]).
use serde::Serialize;
use sqlx::SqliteExecutor;
use utoipa::ToSchema;

/// Who did something.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Actor {
    /// `user`, `api_key`, `system` or `cli`.
    pub kind: &'static str,
    pub id: Option<i64>,
    pub name: String,
}

impl Actor {
    pub fn system() -> Self {
        Actor {
            kind: "system",
            id: None,
            name: "system".into(),
        }
    }

    pub fn cli() -> Self {
        Actor {
            kind: "cli",
            id: None,
            name: std::env::var("USER").unwrap_or_else(|_| "cli".into()),
        }
    }

    /// How the actor is named in scan transitions: `user:alice`, `api_key:tablet-1`, `system`.
    pub fn label(&self) -> String {
        if self.kind == "system" {
            "system".into()
        } else {
            format!("{}:{}", self.kind, self.name)
        }
    }
}

/// Appends one audit row. It is chained by [`seal`] (the server seals within a second; the
/// command-line tools right after they write).
pub async fn record<'e>(
    db: impl SqliteExecutor<'e>,
    actor: &Actor,
    action: &str,
    target_kind: &str,
    target_id: Option<i64>,
    detail: Option<serde_json::Value>,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "INSERT INTO audit (actor_kind, actor_id, actor_name, action, target_kind, target_id, detail)
         VALUES (?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(actor.kind)
    .bind(actor.id)
    .bind(&actor.name)
    .bind(action)
    .bind(target_kind)
    .bind(target_id)
    .bind(detail.map(|d| d.to_string()))
    .execute(db)
    .await?;
    Ok(())
}

/// Chains the rows not sealed yet, in id order: each gets the previous row's hash and its own
/// [`row_hash`]. Rows commit in id order (SQLite has one writer), so the unsealed rows are always
/// the last ones. Two sealers at once (the server and a command-line tool) compute the same
/// values, so either may win. The triggers allow exactly this update: a hash set once on an
/// unsealed row whose fields stay as they are. Returns the rows sealed.
pub async fn seal(db: &sqlx::SqlitePool) -> Result<usize, sqlx::Error> {
    let mut sealed = 0;
    loop {
        let last: Option<(i64, String)> = sqlx::query_as(
            "SELECT id, hash FROM audit WHERE hash IS NOT NULL ORDER BY id DESC LIMIT 1",
        )
        .fetch_optional(db)
        .await?;
        let (after, mut prev) = last.unwrap_or((0, String::new()));
        let rows: Vec<AuditEntry> = sqlx::query_as(
            "SELECT id, at, actor_kind, actor_id, actor_name, action, target_kind, target_id,
                 detail, prev_hash, hash FROM audit WHERE id > ? ORDER BY id LIMIT 500",
        )
        .bind(after)
        .fetch_all(db)
        .await?;
        if rows.is_empty() {
            return Ok(sealed);
        }
        for mut r in rows {
            r.prev_hash = Some(prev.clone());
            let hash = row_hash(&r);
            sqlx::query("UPDATE audit SET prev_hash = ?, hash = ? WHERE id = ? AND hash IS NULL")
                .bind(&prev)
                .bind(&hash)
                .bind(r.id)
                .execute(db)
                .await?;
            prev = hash;
            sealed += 1;
        }
    }
}

/// SHA-256 (hex) of a row's previous hash and fields, as a JSON array (one canonical text).
pub fn row_hash(r: &AuditEntry) -> String {
    let text = serde_json::json!([
        r.prev_hash.as_deref().unwrap_or(""),
        r.id,
        r.at,
        r.actor_kind,
        r.actor_id,
        r.actor_name,
        r.action,
        r.target_kind,
        r.target_id,
        r.detail,
    ])
    .to_string();
    crate::identity::token_hash(&text)
}

/// What `spinesweep audit verify` found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChainReport {
    pub rows: i64,
    /// The last rows, not sealed yet (the server seals within a second).
    pub unsealed_rows: i64,
    pub ok: bool,
    /// The first row that breaks the chain, and why.
    pub first_bad_id: Option<i64>,
    pub reason: Option<String>,
    /// The last row's hash: written down elsewhere, it shows later that no row was cut off the end.
    pub last_hash: Option<String>,
}

/// Recomputes the chain over every row in id order.
pub async fn verify(db: &sqlx::SqlitePool) -> Result<ChainReport, sqlx::Error> {
    let rows: Vec<AuditEntry> = sqlx::query_as(
        "SELECT id, at, actor_kind, actor_id, actor_name, action, target_kind, target_id, detail,
             prev_hash, hash FROM audit ORDER BY id",
    )
    .fetch_all(db)
    .await?;
    let mut report = ChainReport {
        rows: rows.len() as i64,
        unsealed_rows: 0,
        ok: true,
        first_bad_id: None,
        reason: None,
        last_hash: None,
    };
    let mut prev: Option<&AuditEntry> = None;
    for r in &rows {
        let bad = match (&r.hash, report.unsealed_rows) {
            (None, _) => {
                report.unsealed_rows += 1;
                None
            }
            (Some(_), n) if n > 0 => Some("a sealed row after an unsealed one".to_string()),
            (Some(h), _) => {
                let want_prev = prev.and_then(|p| p.hash.clone()).unwrap_or_default();
                if prev.is_some_and(|p| p.id + 1 != r.id) {
                    Some(format!("rows are missing before id {}", r.id))
                } else if r.prev_hash.as_deref() != Some(want_prev.as_str()) {
                    Some("its previous hash is not the previous row's hash".into())
                } else if *h != row_hash(r) {
                    Some("its fields do not match its hash".into())
                } else {
                    None
                }
            }
        };
        if let Some(why) = bad {
            report.ok = false;
            report.first_bad_id = Some(r.id);
            report.reason = Some(why);
            break;
        }
        prev = Some(r);
    }
    report.last_hash = rows.iter().rev().find_map(|r| r.hash.clone());
    Ok(report)
}

/// One audit row as the API shows it.
#[derive(Debug, Serialize, sqlx::FromRow, ToSchema)]
pub struct AuditEntry {
    pub id: i64,
    pub at: String,
    pub actor_kind: String,
    pub actor_id: Option<i64>,
    pub actor_name: String,
    pub action: String,
    pub target_kind: String,
    pub target_id: Option<i64>,
    /// JSON text.
    pub detail: Option<String>,
    /// The previous row's hash and this row's ([`row_hash`]); `null` until the row is sealed.
    pub prev_hash: Option<String>,
    pub hash: Option<String>,
}
