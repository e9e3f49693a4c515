//! Service configuration (`--config FILE`, JSON). Every field has a default.

use std::path::Path;
use std::time::Duration;

use serde::{Deserialize, Serialize};

/// How the service waits for requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum WaitMode {
    /// Spin on the request queue (lowest latency, one core busy). Clients need not notify.
    Poll,
    /// Sleep on the `request-ready` event; clients must notify (`FLAG_NOTIFY` clients do).
    #[default]
    Blocking,
}

/// Scheduling class of the model's compute threads (the model thread and the rayon pool).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ComputePriority {
    /// The scheduler's default for every thread.
    #[default]
    Normal,
    /// `SCHED_IDLE`: any other thread that wakes takes the core at once. The kernel's EEVDF
    /// scheduler lets a running thread finish its slice (milliseconds) before a woken one of
    /// equal class runs, whatever its nice value, so on a shared core the serving loop's
    /// replies waited for the model; an idle-class thread is preempted on the spot. The cost:
    /// any other runnable thread on the machine comes before the model.
    Idle,
}

/// Dynamic batching.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BatchingConfig {
    /// Off: every model step runs alone, at once.
    pub enabled: bool,
    /// Most sessions per forward pass.
    pub max_batch: usize,
    /// Longest wait, after the first model step arrived, for more (microseconds).
    pub max_wait_us: u64,
}

impl Default for BatchingConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            max_batch: 8,
            max_wait_us: 500,
        }
    }
}

/// The whole service configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Instance name (iceoryx2 services `samtm/<name>/...`).
    pub name: String,
    /// Domain (iceoryx2 prefix); `None` = `SAMTM_DOMAIN` or the default.
    pub domain: Option<String>,
    /// Wait mode.
    pub wait_mode: WaitMode,
    /// Batching.
    pub batching: BatchingConfig,
    /// Most open sessions; further episode starts are rejected.
    pub max_sessions: usize,
    /// Sessions without a request for this long are released (seconds).
    pub idle_timeout_s: f64,
    /// Period of dead-client checks, idle expiry and signal checks (milliseconds).
    pub housekeeping_ms: u64,
    /// Forward passes at start-up before serving.
    pub warmup_runs: usize,
    /// Blocking mode: keep spinning this long after the last request before sleeping
    /// (microseconds; 0 = sleep at once). A request that follows that fast is taken without a
    /// wake-up, which costs tens of microseconds on a VM; the spin costs nothing when idle.
    pub spin_before_sleep_us: u64,
    /// Blocking mode: after a `request-ready` wake-up that brought no request yet (a client's
    /// pre-wake, `Client::prewake`: "a request follows"), spin this long for it before
    /// sleeping again (microseconds; 0 = sleep at once). The wake-up then happens while the
    /// client still prepares its request, not after it sent it.
    pub wake_spin_us: u64,
    /// Run the model on a thread of its own, so the loop keeps answering steps between
    /// queries, health and end-session requests while a batch runs (on by default; off runs
    /// it on the loop's thread and saves a thread hand-off per model step).
    pub model_thread: bool,
    /// Scheduling class of the compute threads.
    pub compute_priority: ComputePriority,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            name: samtm_shm_schemas::names::DEFAULT_NAME.to_owned(),
            domain: None,
            wait_mode: WaitMode::default(),
            batching: BatchingConfig::default(),
            max_sessions: 64,
            idle_timeout_s: 300.0,
            housekeeping_ms: 50,
            warmup_runs: 2,
            spin_before_sleep_us: 50,
            wake_spin_us: 2_000,
            model_thread: true,
            compute_priority: ComputePriority::default(),
        }
    }
}

/// Why a config file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// Unreadable file.
    #[error("reading {path}: {source}")]
    Io {
        /// Path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// Not valid JSON for `ServiceConfig`.
    #[error("parsing {path}: {source}")]
    Parse {
        /// Path.
        path: String,
        /// Cause.
        source: serde_json::Error,
    },
    /// A value out of range.
    #[error("invalid config: {0}")]
    Invalid(&'static str),
}

impl ServiceConfig {
    /// Reads and validates a JSON config file.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: shown.clone(),
            source,
        })?;
        let config: Self = serde_json::from_str(&text).map_err(|source| ConfigError::Parse {
            path: shown,
            source,
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.batching.max_batch == 0 || self.batching.max_batch > 64 {
            return Err(ConfigError::Invalid("batching.max_batch must be 1..=64"));
        }
        if self.max_sessions == 0 {
            return Err(ConfigError::Invalid("max_sessions must be at least 1"));
        }
        if !(self.idle_timeout_s.is_finite() && self.idle_timeout_s > 0.0) {
            return Err(ConfigError::Invalid("idle_timeout_s must be positive"));
        }
        if self.housekeeping_ms == 0 {
            return Err(ConfigError::Invalid("housekeeping_ms must be at least 1"));
        }
        if self.spin_before_sleep_us > 10_000 {
            return Err(ConfigError::Invalid(
                "spin_before_sleep_us must be at most 10000 (10 ms)",
            ));
        }
        if self.wake_spin_us > 10_000 {
            return Err(ConfigError::Invalid(
                "wake_spin_us must be at most 10000 (10 ms)",
            ));
        }
        Ok(())
    }

    /// Idle timeout as a duration.
    pub fn idle_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.idle_timeout_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compute_priority_parses_by_name_and_defaults_to_normal() {
        let parse = |text: &str| serde_json::from_str::<ServiceConfig>(text);
        assert_eq!(
            parse("{}").expect("empty").compute_priority,
            ComputePriority::Normal
        );
        assert_eq!(
            parse(r#"{"compute_priority": "idle"}"#)
                .expect("idle")
                .compute_priority,
            ComputePriority::Idle
        );
        let refused = parse(r#"{"compute_priority": "fast"}"#).expect_err("unknown class");
        assert!(refused.to_string().contains("unknown variant"), "{refused}");
    }

    #[test]
    fn the_spins_are_bounded() {
        let parse = |text: &str| serde_json::from_str::<ServiceConfig>(text).expect("parses");
        assert_eq!(parse("{}").wake_spin_us, 2_000);
        assert!(parse(r#"{"wake_spin_us": 0}"#).validate().is_ok());
        let too_long = parse(r#"{"wake_spin_us": 20000}"#).validate();
        assert!(
            matches!(too_long, Err(ConfigError::Invalid(m)) if m.contains("wake_spin_us")),
            "{too_long:?}"
        );
        assert!(parse(r#"{"spin_before_sleep_us": 10001}"#)
            .validate()
            .is_err());
    }
}
