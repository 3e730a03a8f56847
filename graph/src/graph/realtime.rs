//! `[realtime]`: where a graph's node loops sit in the machine's scheduler
//! (the whole graph's, and per node `realtime = { ... }`). Data only: the
//! node shell applies it (`lagnet_runtime::realtime`), `sim` ignores it
//! (placement in time changes no result of virtual time).
//!
//! ```toml
//! [realtime]
//! policy = "fifo"        # "other" (the default), "fifo" or "rr"
//! priority = 50          # 1..=99 with fifo/rr
//! lock_memory = true     # mlockall: no page fault on the loop's path
//! cpus = [1]             # the CPUs the loops may run on
//! spin_us = 0            # wake this early and spin to the deadline
//! ```

use crate::config::{ConfigError, Reader};
use serde::{Deserialize, Serialize};

/// A real-time scheduling policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RtPolicy {
    /// The default time-sharing scheduler: nothing asked.
    #[default]
    Other,
    Fifo,
    Rr,
}

/// What a node process asks of the scheduler.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Realtime {
    #[serde(default)]
    pub policy: RtPolicy,
    /// 1..=99 for `fifo`/`rr`.
    #[serde(default)]
    pub priority: i32,
    #[serde(default)]
    pub lock_memory: bool,
    /// Empty: any CPU.
    #[serde(default)]
    pub cpus: Vec<usize>,
    #[serde(default)]
    pub spin_us: u64,
}

impl Realtime {
    /// Nothing asked (the default scheduler, no lock, any CPU, no spin).
    pub fn is_default(&self) -> bool {
        *self == Realtime::default()
    }
}

/// The `realtime` table in `r` (a graph's `[realtime]` or a node's), over
/// `base` (the graph's, for a node).
pub(crate) fn parse_realtime(r: &Reader, base: &Realtime) -> Result<Option<Realtime>, ConfigError> {
    let Some(t) = r.opt_table("realtime")? else {
        return Ok(None);
    };
    let mut rt = base.clone();
    if let Some(p) = t.opt_str("policy")? {
        rt.policy = match p.as_str() {
            "other" => RtPolicy::Other,
            "fifo" => RtPolicy::Fifo,
            "rr" => RtPolicy::Rr,
            x => {
                return Err(t.error(
                    "policy",
                    format!("unknown policy \"{x}\" (known: other, fifo, rr)"),
                ))
            }
        };
    }
    if let Some(p) = t.opt_u64("priority")? {
        if !(1..=99).contains(&p) {
            return Err(t.error("priority", format!("{p}: a real-time priority is 1..=99")));
        }
        rt.priority = p as i32;
    }
    if rt.policy != RtPolicy::Other && rt.priority == 0 {
        rt.priority = 50;
    }
    if let Some(b) = t.opt_bool("lock_memory")? {
        rt.lock_memory = b;
    }
    if let Some(c) = t.opt_vec_f64("cpus")? {
        let mut cpus = Vec::new();
        for x in c {
            if !(x >= 0.0 && x.fract() == 0.0 && x < 1024.0) {
                return Err(t.error("cpus", format!("{x}: a CPU number, 0..1024")));
            }
            cpus.push(x as usize);
        }
        rt.cpus = cpus;
    }
    if let Some(s) = t.opt_u64("spin_us")? {
        if s > 1000 {
            return Err(t.error(
                "spin_us",
                format!("{s} us: at most 1000 (the spin is CPU spent every tick)"),
            ));
        }
        rt.spin_us = s;
    }
    t.finish()?;
    Ok(Some(rt))
}
