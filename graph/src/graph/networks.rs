//! Shared networks as graph data (issue 29): `[networks.<name>]` declares a
//! medium ([`crate::net::medium`]); a route crosses it with
//! `network = "<name>"`. The network's stations are the nodes that send
//! and read on its routes, plus the stations its background sources name.
//!
//! ```toml
//! [networks.can0]
//! medium = "can"        # fifo | csma-cd | can | tdma | switched
//! rate = 125e3          # bit/s
//! min_frame = 47        # bits: a shorter frame takes this long
//! loss = 0.0            # a transmitted frame lost anyway
//! guard = 1e-3          # s: see NetworkDecl::guard
//! trace = [0.0, 0.1]    # publish its activity then (NetworkDecl::trace)
//! [[networks.can0.background]]
//! from = "ecu"          # a station (a node, or a name of its own)
//! bits = 111
//! priority = 1
//! periodic = 2e-3       # or poisson = <frames/s>, bernoulli = { tick, p },
//!                       # on_off = { on, off, period }
//! ```
//!
//! One channel node carries every route of a network (its emulation is
//! one model in one process), unsplit.

use crate::config::{ConfigError, Reader};
use crate::net::medium::{Access, Background, NetworkSpec, Pattern, Radio};
pub use crate::net::route::RouteNet;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// The default guard in wall seconds: what a message may take from its
/// sender to the channel, half of it (the channel sends its deliveries
/// the other half ahead of their due time, so that they reach their
/// readers by then).
pub const DEFAULT_GUARD_WALL_S: f64 = 2e-3;

/// The media a graph names, as `medium = "..."`.
pub const MEDIA: &[&str] = &["fifo", "csma-cd", "can", "tdma", "switched", "wireless"];

/// A network as the graph declares it: its medium with stations still by
/// name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkDecl {
    pub name: String,
    pub medium: MediumDecl,
    pub rate: f64,
    pub min_frame: u32,
    pub loss: f64,
    /// How long (simulation s) the network's emulation waits for every
    /// frame that entered at t before it decides what happens at t (in
    /// `run` the channel's messages reach it a little after their sample
    /// time). Every frame's delay includes it, as a gateway's
    /// store-and-forward latency would; the same in `run` and in `sim`,
    /// so `sim` takes the same decisions. A frame that reaches the
    /// channel later than this (a stalled sender) enters when it arrives,
    /// and is counted late. Default: [`DEFAULT_GUARD_WALL_S`] of wall
    /// time at the graph's speed.
    pub guard: f64,
    pub background: Vec<BackgroundDecl>,
    /// Salt of the network's random draws (with the graph's seed).
    pub seed: u64,
    /// `trace = true` (the whole run) or `trace = [from, to]` (simulation
    /// s): the channel publishes the medium's activity in that window, each
    /// station idle, sending or colliding, on `<channel>/<network>/activity`
    /// (a schedule plot's data).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trace: Option<(f64, f64)>,
}

/// A medium as the graph declares it, with its own numbers; stations by
/// name ([`crate::net::medium::Access`] has them by index).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum MediumDecl {
    /// `queue`: frames that may wait besides the one on the wire.
    Fifo {
        queue: usize,
    },
    CsmaCd,
    Can,
    /// Slot length (s) and the station owning each slot of the cycle.
    Tdma {
        slot: f64,
        schedule: Vec<String>,
    },
    /// The switch's memory (bytes).
    Switched {
        memory: usize,
    },
    /// The radio's numbers, fixed positions and tracked ones.
    Wireless(RadioDecl),
}

impl MediumDecl {
    /// Its name in a graph file (`medium = "..."`).
    pub fn name(&self) -> &'static str {
        match self {
            MediumDecl::Fifo { .. } => "fifo",
            MediumDecl::CsmaCd => "csma-cd",
            MediumDecl::Can => "can",
            MediumDecl::Tdma { .. } => "tdma",
            MediumDecl::Switched { .. } => "switched",
            MediumDecl::Wireless(_) => "wireless",
        }
    }
}

impl NetworkDecl {
    /// A wireless network's radio.
    pub fn radio(&self) -> Option<&RadioDecl> {
        match &self.medium {
            MediumDecl::Wireless(r) => Some(r),
            _ => None,
        }
    }
}

/// A wireless network's radio (`medium = "wireless"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RadioDecl {
    /// Everything but the positions, as the medium has them.
    pub radio: Radio,
    /// Fixed positions by station (m).
    pub positions: BTreeMap<String, [f64; 2]>,
    pub track: Option<TrackDecl>,
}

/// Where a sending station is: key `key` with `*` its name, x and y its
/// fields (`track = { key = "*/state", x = "q[0]", y = "q[1]" }`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackDecl {
    pub key: String,
    pub x: (String, usize),
    pub y: (String, usize),
}

impl TrackDecl {
    /// The key station `station` is tracked on.
    pub fn key_of(&self, station: &str) -> String {
        self.key.replace('*', station)
    }
}

/// `"q[0]"` as ("q", 0).
fn field_index(r: &Reader, key: &str) -> Result<(String, usize), ConfigError> {
    let v = r.str(key)?;
    let bad = || r.error(key, format!("\"{v}\": a field and an index, like \"q[0]\""));
    let (name, rest) = v.split_once('[').ok_or_else(bad)?;
    let idx = rest
        .strip_suffix(']')
        .ok_or_else(bad)?
        .parse::<usize>()
        .map_err(|_| bad())?;
    if name.is_empty() {
        return Err(bad());
    }
    Ok((name.to_string(), idx))
}

fn parse_radio(r: &Reader) -> Result<RadioDecl, ConfigError> {
    let d = Radio::new(0);
    let num = |k: &str, def: f64| -> Result<f64, ConfigError> {
        let v = r.f64_or(k, def)?;
        if !v.is_finite() {
            return Err(r.error(k, "a finite number"));
        }
        Ok(v)
    };
    let pos = |k: &str, def: f64| -> Result<f64, ConfigError> {
        let v = num(k, def)?;
        if v <= 0.0 {
            return Err(r.error(k, format!("{v}: must be > 0")));
        }
        Ok(v)
    };
    let int = |k: &str, def: u32| -> Result<u32, ConfigError> {
        Ok(match r.opt_u64(k)? {
            None => def,
            Some(v) if v < (1 << 20) => v as u32,
            Some(v) => return Err(r.error(k, format!("{v}: below 2^20"))),
        })
    };
    let radio = Radio {
        power_dbm: num("power_dbm", d.power_dbm)?,
        threshold_dbm: num("threshold_dbm", d.threshold_dbm)?,
        exponent: pos("exponent", d.exponent)?,
        sir_db: num("sir_db", d.sir_db)?,
        difs: pos("difs", d.difs)?,
        slot: pos("slot", d.slot)?,
        cw_min: int("cw_min", d.cw_min)?,
        cw_max: int("cw_max", d.cw_max)?,
        retry_limit: int("retry_limit", d.retry_limit)?,
        ack_timeout: pos("ack_timeout", d.ack_timeout)?,
        positions: vec![],
    };
    if radio.cw_min > radio.cw_max {
        return Err(r.error("cw_min", "must be <= cw_max"));
    }
    let mut positions = BTreeMap::new();
    if let Some(p) = r.opt_table("positions")? {
        for k in p.keys() {
            let v = p.vec_f64(&k)?;
            if v.len() != 2 || !v.iter().all(|x| x.is_finite()) {
                return Err(p.error(&k, "a position [x, y] (m)"));
            }
            positions.insert(k, [v[0], v[1]]);
        }
        p.finish()?;
    }
    let track = match r.opt_table("track")? {
        None => None,
        Some(t) => {
            let key = t.str("key")?;
            if !key.contains('*') {
                return Err(t.error(
                    "key",
                    format!("\"{key}\": `*` stands for the station's name, as in \"*/state\""),
                ));
            }
            let tr = TrackDecl {
                key,
                x: field_index(&t, "x")?,
                y: field_index(&t, "y")?,
            };
            t.finish()?;
            Some(tr)
        }
    };
    Ok(RadioDecl {
        radio,
        positions,
        track,
    })
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackgroundDecl {
    pub from: String,
    pub to: String,
    pub bits: u32,
    pub priority: u32,
    pub pattern: Pattern,
}

fn positive(r: &Reader, key: &str, v: f64, unit: &str) -> Result<f64, ConfigError> {
    if !(v.is_finite() && v > 0.0) {
        return Err(r.error(key, format!("{v} {unit}: must be > 0")));
    }
    Ok(v)
}

/// `trace = true | false | [from, to]`.
fn parse_trace(r: &Reader) -> Result<Option<(f64, f64)>, ConfigError> {
    if !r.has("trace") {
        return Ok(None);
    }
    if let Ok(Some(on)) = r.opt_bool("trace") {
        return Ok(on.then_some((0.0, f64::INFINITY)));
    }
    let w = r.opt_vec_f64("trace").ok().flatten().unwrap_or_default();
    match w[..] {
        [a, b] if a >= 0.0 && b > a && b.is_finite() => Ok(Some((a, b))),
        _ => Err(r.error(
            "trace",
            "true (the whole run) or [from, to]: a window in simulation s, 0 <= from < to",
        )),
    }
}

fn small_u32(r: &Reader, key: &str, v: u64) -> Result<u32, ConfigError> {
    u32::try_from(v).map_err(|_| r.error(key, format!("{v}: at most {}", u32::MAX)))
}

/// Read `[networks]` (none: an empty map).
pub fn parse_networks(
    top: &Reader,
    speed: f64,
) -> Result<BTreeMap<String, NetworkDecl>, ConfigError> {
    let mut out = BTreeMap::new();
    let Some(nets) = top.opt_table("networks")? else {
        return Ok(out);
    };
    for (i, name) in nets.keys().into_iter().enumerate() {
        let r = nets.table(&name)?;
        if !super::valid_name(&name) {
            return Err(r.error(
                "",
                format!("network name \"{name}\": lowercase letters, digits, '_' or '-'"),
            ));
        }
        let medium = r.str("medium")?;
        if !MEDIA.contains(&medium.as_str()) {
            return Err(r.error(
                "medium",
                format!("unknown medium \"{medium}\" (known: {})", MEDIA.join(", ")),
            ));
        }
        let rate = positive(&r, "rate", r.f64("rate")?, "bit/s")?;
        let default_min = if medium == "csma-cd" { 512 } else { 1 };
        let min_frame = match r.opt_u64("min_frame")? {
            None => default_min,
            Some(0) => return Err(r.error("min_frame", "at least 1 bit")),
            Some(v) => small_u32(&r, "min_frame", v)?,
        };
        let loss = r.f64_or("loss", 0.0)?;
        if !(0.0..1.0).contains(&loss) {
            return Err(r.error("loss", format!("{loss}: a probability in [0, 1)")));
        }
        let guard = r.f64_or("guard", DEFAULT_GUARD_WALL_S * speed)?;
        let trace = parse_trace(&r)?;
        if !(guard.is_finite() && guard > 0.0 && guard <= 1.0) {
            return Err(r.error("guard", format!("{guard} s: in (0, 1] s")));
        }
        let only = |key: &str, m: &str| -> Result<(), ConfigError> {
            if r.has(key) && medium != m {
                return Err(r.error(key, format!("only a {m} network has `{key}`")));
            }
            Ok(())
        };
        only("queue", "fifo")?;
        only("memory", "switched")?;
        if r.has("slot") && medium != "tdma" && medium != "wireless" {
            return Err(r.error("slot", "only a tdma or a wireless network has `slot`"));
        }
        if medium != "wireless" {
            for k in [
                "power_dbm",
                "threshold_dbm",
                "exponent",
                "sir_db",
                "difs",
                "cw_min",
                "cw_max",
                "retry_limit",
                "ack_timeout",
                "positions",
                "track",
            ] {
                only(k, "wireless")?;
            }
        }
        only("schedule", "tdma")?;
        let medium = match medium.as_str() {
            "fifo" => MediumDecl::Fifo {
                queue: r.opt_u64("queue")?.unwrap_or(1 << 20) as usize,
            },
            "csma-cd" => MediumDecl::CsmaCd,
            "can" => MediumDecl::Can,
            "tdma" => {
                let slot = positive(&r, "slot", r.f64("slot")?, "s")?;
                let schedule = r
                    .opt_strings("schedule")?
                    .ok_or_else(|| r.error("schedule", "missing (the station of each slot)"))?;
                if schedule.is_empty() {
                    return Err(r.error("schedule", "at least one slot"));
                }
                MediumDecl::Tdma { slot, schedule }
            }
            "switched" => MediumDecl::Switched {
                memory: r
                    .opt_u64("memory")?
                    .ok_or_else(|| r.error("memory", "missing (the switch's memory in bytes)"))?
                    as usize,
            },
            _ => MediumDecl::Wireless(parse_radio(&r)?),
        };
        let mut background = Vec::new();
        for b in r.tables("background")? {
            let from = b.str("from")?;
            let to = b.opt_str("to")?.unwrap_or_else(|| from.clone());
            let bits = small_u32(
                &b,
                "bits",
                b.opt_u64("bits")?
                    .ok_or_else(|| b.error("bits", "missing (the frame size in bits)"))?,
            )?;
            let priority = small_u32(&b, "priority", b.opt_u64("priority")?.unwrap_or(0))?;
            let mut patterns = Vec::new();
            if let Some(p) = b.opt_f64("periodic")? {
                let offset = b.f64_or("offset", 0.0)?;
                if offset < 0.0 {
                    return Err(b.error("offset", "must be >= 0 s"));
                }
                patterns.push(Pattern::Periodic {
                    period: positive(&b, "periodic", p, "s")?,
                    offset,
                });
            }
            if let Some(rate) = b.opt_f64("poisson")? {
                patterns.push(Pattern::Poisson {
                    rate: positive(&b, "poisson", rate, "frames/s")?,
                });
            }
            if let Some(t) = b.opt_table("bernoulli")? {
                let tick = positive(&t, "tick", t.f64("tick")?, "s")?;
                let p = t.f64("p")?;
                if !(0.0..=1.0).contains(&p) {
                    return Err(t.error("p", format!("{p}: a probability")));
                }
                t.finish()?;
                patterns.push(Pattern::Bernoulli { tick, p });
            }
            if let Some(t) = b.opt_table("on_off")? {
                let on = positive(&t, "on", t.f64("on")?, "s")?;
                let off = t.f64("off")?;
                if off < 0.0 {
                    return Err(t.error("off", "must be >= 0 s"));
                }
                let period = positive(&t, "period", t.f64("period")?, "s")?;
                t.finish()?;
                patterns.push(Pattern::OnOff { on, off, period });
            }
            if patterns.len() != 1 {
                return Err(b.error(
                    "",
                    "give one of periodic = <s>, poisson = <frames/s>, bernoulli = { tick, p }, on_off = { on, off, period }",
                ));
            }
            b.finish()?;
            background.push(BackgroundDecl {
                from,
                to,
                bits,
                priority,
                pattern: patterns.remove(0),
            });
        }
        r.finish()?;
        out.insert(
            name.clone(),
            NetworkDecl {
                name,
                medium,
                rate,
                min_frame,
                loss,
                guard,
                background,
                seed: i as u64,
                trace,
            },
        );
    }
    nets.finish()?;
    Ok(out)
}

impl NetworkDecl {
    /// The stations: every route end and every background station, by
    /// name, sorted (a TDMA schedule names some of them) (a station's index breaks ties: CAN's lower
    /// identifier, the order CSMA/CD stations sense in).
    pub fn stations(&self, ends: &[(String, String)]) -> Vec<String> {
        let mut s: BTreeSet<String> = BTreeSet::new();
        for (a, b) in ends {
            s.insert(a.clone());
            s.insert(b.clone());
        }
        for b in &self.background {
            s.insert(b.from.clone());
            s.insert(b.to.clone());
        }
        s.into_iter().collect()
    }

    /// The medium's model for these stations (sorted, from
    /// [`NetworkDecl::stations`]); `graph_seed` with the network's own
    /// salt seeds it.
    pub fn spec(&self, stations: &[String], graph_seed: u64) -> Result<NetworkSpec, String> {
        self.spec_at(stations, graph_seed).map_err(|(_, e)| e)
    }

    /// [`NetworkDecl::spec`], its error with the field of the network's
    /// table it is about (`schedule`, `background`; "" for the table).
    pub fn spec_at(
        &self,
        stations: &[String],
        graph_seed: u64,
    ) -> Result<NetworkSpec, (&'static str, String)> {
        let at = |field: &'static str| {
            move |name: &String| -> Result<usize, (&'static str, String)> {
                stations
                    .iter()
                    .position(|s| s == name)
                    .ok_or_else(|| (field, format!("network {}: no station {name}", self.name)))
            }
        };
        let access = match &self.medium {
            MediumDecl::Fifo { queue } => Access::Fifo { queue: *queue },
            MediumDecl::CsmaCd => Access::CsmaCd,
            MediumDecl::Can => Access::Can,
            MediumDecl::Tdma { slot, schedule } => Access::Tdma {
                slot: *slot,
                schedule: schedule
                    .iter()
                    .map(at("schedule"))
                    .collect::<Result<_, _>>()?,
            },
            MediumDecl::Switched { memory } => Access::Switched { memory: *memory },
            MediumDecl::Wireless(rd) => {
                let mut radio = rd.radio.clone();
                // a tracked station without a fixed one starts at its
                // first tracked position (the medium uses the track once
                // it has one)
                radio.positions = stations
                    .iter()
                    .map(|s| rd.positions.get(s).copied().unwrap_or([0.0, 0.0]))
                    .collect();
                Access::Wireless(radio)
            }
        };
        let background = self
            .background
            .iter()
            .map(|b| {
                Ok(Background {
                    station: at("background")(&b.from)?,
                    to: at("background")(&b.to)?,
                    bits: b.bits,
                    priority: b.priority,
                    pattern: b.pattern.clone(),
                })
            })
            .collect::<Result<_, (&'static str, String)>>()?;
        let spec = NetworkSpec {
            access,
            rate: self.rate,
            min_frame: self.min_frame,
            loss: self.loss,
            seed: graph_seed ^ (0x9e37_79b9_7f4a_7c15u64.wrapping_mul(self.seed + 1)),
            stations: stations.to_vec(),
            background,
        };
        // (what the graph file's reader let through is valid: an error
        // here is about the network as a whole)
        spec.validate()
            .map_err(|e| ("", format!("network {}: {e}", self.name)))?;
        Ok(spec)
    }
}
