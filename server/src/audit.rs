//! The audit trail: who did what to which record, when.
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

/// Appends one audit row.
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
}
