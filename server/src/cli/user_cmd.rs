//! `spinesweep user add` and `spinesweep apikey create`: accounts and tablet keys from the command
//! line (the password is read from stdin, never from an argument).
use super::{print_json, CliError};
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
        other => CliError::Failed(anyhow::anyhow!("{other}: {other:?}")),
    }
}

pub fn run_user(a: UserArgs) -> Result<(), CliError> {
    let UserWhat::Add(a) = a.what;
    auth::check_name(&a.name).map_err(|e| CliError::Usage(format!("NAME: {e}")))?;
    let mut password = String::new();
    std::io::stdin()
        .lock()
        .read_line(&mut password)
        .map_err(|e| CliError::Usage(format!("reading the password from stdin: {e}")))?;
    let password = password.trim_end_matches(['\n', '\r']);
    auth::check_password(password)
        .map_err(|e| CliError::Usage(format!("password (stdin): {e}")))?;
    let (rt, pool) = super::serve_cmd::open_db(&a.config)?;
    let passwords = spinesweep_server::passwords::PasswordPool::new(1, 1)
        .map_err(|e| CliError::Failed(anyhow::anyhow!("starting the password hashing: {e}")))?;
    let id = rt
        .block_on(async {
            let id = auth::create_user(&pool, &passwords, &a.name, a.role, password).await?;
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
    let ApiKeyWhat::Create(a) = a.what;
    auth::check_name(&a.name).map_err(|e| CliError::Usage(format!("--name: {e}")))?;
    let (rt, pool) = super::serve_cmd::open_db(&a.config)?;
    let (id, key) = rt
        .block_on(async {
            let (id, key) = auth::create_api_key(&pool, &a.name).await?;
            if a.phi {
                sqlx::query("UPDATE api_keys SET phi = 1 WHERE id = ?")
                    .bind(id)
                    .execute(&pool)
                    .await?;
            }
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
