//! The run's secret: made by the launcher, handed to its children, carried by every message.

/// 128 random bits the launcher makes per run and hands to its children in the
/// environment ([`SECRET_ENV`], not the command line, which every local user can read);
/// `launcher remove` reads it from the run folder's owner-only `run.secret`.
pub type Secret = [u8; 16];

/// The environment variable that hands a run's secret to its processes (hex).
pub const SECRET_ENV: &str = "DYNCOOP_RUN_SECRET";

/// A new secret from the operating system's random source.
pub fn new_secret() -> std::io::Result<Secret> {
    use std::io::Read;
    let mut s = [0u8; 16];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut s)?;
    Ok(s)
}

/// The secret as 32 hex digits.
pub fn secret_hex(s: &Secret) -> String {
    s.iter().map(|b| format!("{b:02x}")).collect()
}

/// The secret from 32 hex digits.
pub fn parse_secret(hex: &str) -> Option<Secret> {
    let hex = hex.trim();
    if hex.len() != 32 || !hex.is_ascii() {
        return None;
    }
    let mut s = [0u8; 16];
    for (k, b) in s.iter_mut().enumerate() {
        *b = u8::from_str_radix(&hex[2 * k..2 * k + 2], 16).ok()?;
    }
    Some(s)
}

/// The secret handed over in [`SECRET_ENV`] (the processes the launcher starts).
pub fn secret_from_env() -> Result<Secret, SecretError> {
    let v = std::env::var(SECRET_ENV).map_err(|cause| SecretError::Missing { cause })?;
    parse_secret(&v).ok_or(SecretError::Malformed)
}

/// Why the run's secret is not in the environment ([`secret_from_env`]).
#[derive(Debug, thiserror::Error)]
pub enum SecretError {
    /// [`SECRET_ENV`] is not set, or not Unicode.
    #[error(
        "{SECRET_ENV}: {cause} (the launcher hands it to the processes it starts; an agent \
         started by hand takes --secret-file <run folder>/run.secret)"
    )]
    Missing {
        /// Why it could not be read.
        cause: std::env::VarError,
    },
    /// [`SECRET_ENV`] is set but not 32 hex digits.
    #[error("{SECRET_ENV} is not 32 hex digits")]
    Malformed,
}
