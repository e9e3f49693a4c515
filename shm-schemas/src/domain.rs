//! iceoryx2 configuration: a samtm "domain" is an iceoryx2 `global.prefix`, so services of
//! different domains (parallel tests, several deployments) never see each other. The config
//! is built in code and handed to every node, so no config file is looked up (and no
//! "no config file found" warning is logged).

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, SemanticString};

/// Environment variable naming the domain when none is given explicitly.
pub const DOMAIN_ENV: &str = "SAMTM_DOMAIN";

/// Domain used when neither an argument nor `SAMTM_DOMAIN` names one.
pub const DEFAULT_DOMAIN: &str = "samtm";

/// Why a domain name is unusable.
#[derive(Debug, thiserror::Error)]
pub enum DomainError {
    /// Only `[A-Za-z0-9_-]`, 1 to 32 characters.
    #[error("invalid samtm domain {0:?}: use 1 to 32 characters of [A-Za-z0-9_-]")]
    Invalid(String),
}

/// The file prefix of a domain: `<domain>_`.
pub fn prefix(domain: &str) -> String {
    format!("{domain}_")
}

/// The domain from the argument, else `SAMTM_DOMAIN`, else `DEFAULT_DOMAIN`.
pub fn resolve(domain: Option<&str>) -> String {
    match domain {
        Some(d) => d.to_owned(),
        None => std::env::var(DOMAIN_ENV).unwrap_or_else(|_| DEFAULT_DOMAIN.to_owned()),
    }
}

/// The iceoryx2 config of a domain: defaults with `global.prefix = "<domain>_"`.
pub fn config(domain: &str) -> Result<Config, DomainError> {
    let valid = !domain.is_empty()
        && domain.len() <= 32
        && domain
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if !valid {
        return Err(DomainError::Invalid(domain.to_owned()));
    }
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix(domain).as_bytes())
        .map_err(|_| DomainError::Invalid(domain.to_owned()))?;
    Ok(config)
}

/// The iceoryx2 config for samtm clients: `config` with every automatic dead-node cleanup
/// turned off (node creation and destruction, service open).
///
/// Why: the service must let go of a killed client's requests before that client's
/// resources are removed, or iceoryx2 0.10 leaks the connection (D3 in docs/reliability.md).
/// So in a samtm domain only the service cleans up dead processes, and it does so in its
/// housekeeping, after dropping what it holds of them (and at start-up, for a killed
/// predecessor).
pub fn client_config(domain: &str) -> Result<Config, DomainError> {
    let mut config = config(domain)?;
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    config.global.service.cleanup_dead_nodes_on_open = false;
    Ok(config)
}
