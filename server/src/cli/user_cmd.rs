//! `spinesweep user add|list|disable|enable|passwd|revoke-sessions` and `spinesweep apikey
//! create|list|revoke`: accounts and tablet keys from the command line (a password is read from
//! stdin, never from an argument). Each change is audited as the command line's; a running server
//! ends the sessions and sockets it revokes within `sessions::REVOCATION_POLL`.
use super::{print_json, CliError};
use spinesweep_server::accounts;
use spinesweep_server::audit::{self, Actor};
use spinesweep_server::auth::{self, Role};
use spinesweep_server::error::ApiError;
use std::io::BufRead;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct UserArgs {
    #[command(subcommand)]
    what: UserWhat,
}

#[derive(Debug, clap::Subcommand)]
enum UserWhat {
    /// Create an account; the password is the first line of stdin.
    Add(UserAddArgs),
    /// List the accounts (disabled or not, live sessions).
    List(ListArgs),
    /// Disable an account: it cannot sign in, its sessions end.
    Disable(Target),
    /// Enable a disabled account again.
    Enable(Target),
    /// Set an account's password (the first line of stdin); its sessions end.
    Passwd(Target),
    /// End every session of an account.
    RevokeSessions(Target),
}

/// The account, or the API key, a command changes.
#[derive(Debug, clap::Args)]
pub struct Target {
    /// The account's name; for a key, its holder's name or its id.
    name: String,
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
pub struct ListArgs {
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
pub struct UserAddArgs {
    /// Account name (letters, digits, '.', '_', '-').
    name: String,
    /// admin or operator.
    #[arg(long, value_parser = parse_role)]
    role: Role,
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
pub struct ApiKeyArgs {
    #[command(subcommand)]
    what: ApiKeyWhat,
}

#[derive(Debug, clap::Subcommand)]
enum ApiKeyWhat {
    /// Create a read-only API key (shown once; stored hashed).
    Create(ApiKeyCreateArgs),
    /// List the API keys (never the keys).
    List(ListArgs),
    /// Revoke an API key: it stops working.
    Revoke(Target),
}

#[derive(Debug, clap::Args)]
pub struct ApiKeyCreateArgs {
    /// Name of the key's holder (e.g. tablet-1).
    #[arg(long)]
    name: String,
    /// The key may read health data: its DICOM carries the patient's name and birth date
    /// (without it, the pseudonym only).
    #[arg(long)]
    phi: bool,
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

fn parse_role(s: &str) -> Result<Role, String> {
    Role::parse(s).ok_or_else(|| format!("unknown role '{s}' (admin or operator)"))
}

fn api_error(e: ApiError) -> CliError {
    match e {
        ApiError::Validation(f) => CliError::Usage(
            f.iter()
                .map(|(k, v)| format!("{k}: {v}"))
                .collect::<Vec<_>>()
                .join("; "),
        ),
        ApiError::Conflict(m) => CliError::Failed(anyhow::anyhow!(m)),
        ApiError::NotFound(what) => CliError::Usage(format!("no such {what}")),
        other => CliError::Failed(anyhow::anyhow!("{other}: {other:?}")),
    }
}

pub fn run_user(a: UserArgs) -> Result<(), CliError> {
    match a.what {
        UserWhat::Add(a) => add_user(a),
        UserWhat::List(a) => {
            let (rt, pool) = super::serve_cmd::open_db(&a.config)?;
            let users = rt
                .block_on(accounts::list_users(&pool))
                .map_err(api_error)?;
            if a.json {
                return print_json(&serde_json::json!({ "users": users }));
            }
            for u in users {
                let state = if u.disabled_at.is_some() {
                    "disabled"
                } else {
                    "active"
                };
                println!(
                    "{:>4}  {:<24} {:<9} {:<9} {} sessions",
                    u.id, u.name, u.role, state, u.sessions
                );
            }
            Ok(())
        }
        UserWhat::Disable(t) => change_user(t, "disable"),
        UserWhat::Enable(t) => change_user(t, "enable"),
        UserWhat::Passwd(t) => change_user(t, "set_password"),
        UserWhat::RevokeSessions(t) => change_user(t, "revoke_sessions"),
    }
}

/// The first line of stdin, checked as a password.
fn read_password() -> Result<String, CliError> {
    let mut password = String::new();
    std::io::stdin()
        .lock()
        .read_line(&mut password)
        .map_err(|e| CliError::Usage(format!("reading the password from stdin: {e}")))?;
    let password = password.trim_end_matches(['\n', '\r']).to_string();
    auth::check_password(&password)
        .map_err(|e| CliError::Usage(format!("password (stdin): {e}")))?;
    Ok(password)
}

/// One audited change of an account: `disable`, `enable`, `set_password`, `revoke_sessions`.
fn change_user(t: Target, action: &'static str) -> Result<(), CliError> {
    let password = match action {
        "set_password" => Some(read_password()?),
        _ => None,
    };
    let (rt, pool) = super::serve_cmd::open_db(&t.config)?;
    let (user, ended) = rt
        .block_on(async {
            let user = accounts::user_named(&pool, &t.name).await?;
            let ended = match (action, &password) {
                ("disable", _) => accounts::set_disabled(&pool, user.id, true).await?.1,
                ("enable", _) => accounts::set_disabled(&pool, user.id, false).await?.1,
                ("set_password", Some(pw)) => {
                    let passwords = spinesweep_server::passwords::PasswordPool::new(1, 1)
                        .map_err(ApiError::internal)?;
                    accounts::set_password(&pool, &passwords, user.id, pw).await?
                }
                _ => accounts::revoke_sessions(&pool, user.id).await?,
            };
            audit::record(
                &pool,
                &Actor::cli(),
                action,
                "user",
                Some(user.id),
                Some(serde_json::json!({"name": user.name, "sessions_ended": ended})),
            )
            .await?;
            audit::seal(&pool).await?;
            Ok::<_, ApiError>((accounts::user(&pool, user.id).await?, ended))
        })
        .map_err(api_error)?;
    if t.json {
        print_json(&serde_json::json!({
            "id": user.id, "name": user.name, "action": action,
            "disabled": user.disabled_at.is_some(), "sessions_ended": ended}))
    } else {
        println!(
            "{action} '{}' (id {}): {ended} sessions ended",
            user.name, user.id
        );
        Ok(())
    }
}

fn add_user(a: UserAddArgs) -> Result<(), CliError> {
    auth::check_name(&a.name).map_err(|e| CliError::Usage(format!("NAME: {e}")))?;
    let password = read_password()?;
    let (rt, pool) = super::serve_cmd::open_db(&a.config)?;
    let passwords = spinesweep_server::passwords::PasswordPool::new(1, 1)
        .map_err(|e| CliError::Failed(anyhow::anyhow!("starting the password hashing: {e}")))?;
    let id = rt
        .block_on(async {
            let id = auth::create_user(&pool, &passwords, &a.name, a.role, &password).await?;
            audit::record(
                &pool,
                &Actor::cli(),
                "create",
                "user",
                Some(id),
                Some(serde_json::json!({"name": a.name, "role": a.role.as_str()})),
            )
            .await?;
            audit::seal(&pool).await?;
            Ok::<_, ApiError>(id)
        })
        .map_err(api_error)?;
    if a.json {
        print_json(&serde_json::json!({"id": id, "name": a.name, "role": a.role.as_str()}))
    } else {
        println!("created {} '{}' (id {id})", a.role.as_str(), a.name);
        Ok(())
    }
}

pub fn run_apikey(a: ApiKeyArgs) -> Result<(), CliError> {
    match a.what {
        ApiKeyWhat::Create(a) => create_key(a),
        ApiKeyWhat::List(a) => {
            let (rt, pool) = super::serve_cmd::open_db(&a.config)?;
            let keys = rt.block_on(accounts::list_keys(&pool)).map_err(api_error)?;
            if a.json {
                return print_json(&serde_json::json!({ "api_keys": keys }));
            }
            for k in keys {
                let state = k.revoked_at.as_deref().unwrap_or("active");
                let phi = if k.phi { "phi" } else { "pseudonymised" };
                println!("{:>4}  {:<24} {:<13} {state}", k.id, k.name, phi);
            }
            Ok(())
        }
        ApiKeyWhat::Revoke(t) => {
            let (rt, pool) = super::serve_cmd::open_db(&t.config)?;
            let key = rt
                .block_on(async {
                    let key = accounts::key_named(&pool, &t.name).await?;
                    accounts::revoke_key(&pool, key.id).await?;
                    audit::record(
                        &pool,
                        &Actor::cli(),
                        "revoke",
                        "api_key",
                        Some(key.id),
                        Some(serde_json::json!({"name": key.name})),
                    )
                    .await?;
                    audit::seal(&pool).await?;
                    Ok::<_, ApiError>(key)
                })
                .map_err(api_error)?;
            if t.json {
                print_json(&serde_json::json!({"id": key.id, "name": key.name, "revoked": true}))
            } else {
                println!("revoked API key '{}' (id {})", key.name, key.id);
                Ok(())
            }
        }
    }
}

fn create_key(a: ApiKeyCreateArgs) -> Result<(), CliError> {
    auth::check_name(&a.name).map_err(|e| CliError::Usage(format!("--name: {e}")))?;
    let (rt, pool) = super::serve_cmd::open_db(&a.config)?;
    let (id, key) = rt
        .block_on(async {
            let (id, key) = accounts::create_key(&pool, &a.name, a.phi).await?;
            audit::record(
                &pool,
                &Actor::cli(),
                "create",
                "api_key",
                Some(id),
                Some(serde_json::json!({"name": a.name, "phi": a.phi})),
            )
            .await?;
            audit::seal(&pool).await?;
            Ok::<_, ApiError>((id, key))
        })
        .map_err(api_error)?;
    if a.json {
        print_json(&serde_json::json!({"id": id, "name": a.name, "key": key, "phi": a.phi}))
    } else {
        println!("{key}");
        Ok(())
    }
}
