//! What the launcher does about nodes that exit and about runs that end
//! badly: exit policies, restart limits, the verdict's thresholds.

use crate::config::{ConfigError, Reader};
use serde::{Deserialize, Serialize};

/// What the launcher does when a node exits before the end of the run (or
/// with a failure status): `[supervision] on_node_exit` for every node,
/// `on_exit` on a node for that node, `[supervision] recorder` for the
/// recorder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ExitPolicy {
    /// Stop every other node and fail the run, naming the node.
    StopAll,
    /// Leave the node out and let the rest of the graph go on: its readers
    /// see their inputs go stale and apply their kinds' safe actions (a
    /// plant: zero input); the run ends `degraded`, naming the node. E.g. a
    /// crashed recorder must not stop the control loop.
    KeepSafe,
    /// Start the node's process again (on failure or early exit), up to
    /// `restart.max` times, waiting `restart.backoff` s of wall time before
    /// the first attempt and twice as long before each next one; it joins
    /// the running graph at the current time, from its initial state. After
    /// the last attempt the graph is stopped as with `stop-all`. The run
    /// ends `degraded`, naming the restarts.
    Restart,
}

/// Limits of the `restart` policy (`restart = { max = 3, backoff = 0.5 }`
/// on a node or in `[supervision]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RestartLimits {
    pub max: u32,
    /// Wall seconds before the first restart; doubled for each next one.
    pub backoff: f64,
}

impl Default for RestartLimits {
    fn default() -> Self {
        Self {
            max: 3,
            backoff: 0.5,
        }
    }
}

/// `restart = { max, backoff }` of `r`, if given.
pub(crate) fn restart_limits(r: &Reader) -> Result<Option<RestartLimits>, ConfigError> {
    let Some(t) = r.opt_table("restart")? else {
        return Ok(None);
    };
    let d = RestartLimits::default();
    let max = t.opt_u64("max")?.unwrap_or(d.max as u64);
    if !(1..=100).contains(&max) {
        return Err(t.error("max", format!("{max}: restarts from 1 to 100")));
    }
    let backoff = t.f64_or("backoff", d.backoff)?;
    if !(0.0..=60.0).contains(&backoff) {
        return Err(t.error(
            "backoff",
            format!("{backoff} s: from 0 to 60 s of wall time"),
        ));
    }
    t.finish()?;
    Ok(Some(RestartLimits {
        max: max as u32,
        backoff,
    }))
}

impl ExitPolicy {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "stop-all" => Some(Self::StopAll),
            "keep-safe" => Some(Self::KeepSafe),
            "restart" => Some(Self::Restart),
            _ => None,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::StopAll => "stop-all",
            Self::KeepSafe => "keep-safe",
            Self::Restart => "restart",
        }
    }
}

/// The exit policy named in field `f` of `r`, if any.
pub(crate) fn exit_policy(r: &Reader, f: &str) -> Result<Option<ExitPolicy>, ConfigError> {
    match r.opt_str(f)? {
        None => Ok(None),
        Some(p) => ExitPolicy::parse(&p).map(Some).ok_or_else(|| {
            r.error(
                f,
                format!("unknown policy \"{p}\" (known: stop-all, keep-safe, restart)"),
            )
        }),
    }
}

/// When a run that ended is not `ok` (`[verdict]`): it is `degraded` when
/// a node missed more than `max_missed` of its deadlines, messages were
/// lost between nodes outside the configured impairments, messages were
/// malformed, the recorder missed messages, or a metric or figure could
/// not be computed; `failed` when a node failed or the run was stopped.
/// A degraded run exits with `degraded_exit` (default 0; the launcher's
/// failures use 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VerdictPolicy {
    pub max_missed: f64,
    pub degraded_exit: u8,
}

impl Default for VerdictPolicy {
    fn default() -> Self {
        Self {
            max_missed: 0.01,
            degraded_exit: 0,
        }
    }
}
