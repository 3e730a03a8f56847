//! The impairment syntax of a channel route (docs/channel.md), read from a
//! located table: every error names the file, line and dotted field.

use super::impair::{
    parse_trace, DelayModel, Impairments, Jitter, JitterDist, LossModel, Noise, Order, Quantize,
    JITTER_DISTS,
};
use crate::config::{ConfigError, FileReader, Reader};

fn probability(r: &Reader, key: &str) -> Result<f64, ConfigError> {
    let p = r.f64(key)?;
    if !(0.0..=1.0).contains(&p) {
        return Err(r.error(key, format!("{p} is not a probability in [0, 1]")));
    }
    Ok(p)
}

/// The longest delay a route may have (s).
pub const MAX_DELAY: f64 = 1e7;

pub fn parse_impairments(s: &Reader, read: &FileReader) -> Result<Impairments, ConfigError> {
    let delay = if s.is_table("delay") {
        let d = s.table("delay")?;
        let model = d.str("model")?;
        let m = match model.as_str() {
            "constant" => {
                let v = d.f64("value")?;
                if v < 0.0 {
                    return Err(d.error("value", format!("{v} s: a delay cannot be negative")));
                }
                DelayModel::Constant(v)
            }
            "sine" => {
                let (base, amplitude, frequency) =
                    (d.f64("base")?, d.f64("amplitude")?, d.f64("frequency")?);
                if amplitude < 0.0 || frequency < 0.0 {
                    return Err(d.error("amplitude", "amplitude and frequency must be >= 0"));
                }
                if base - amplitude < 0.0 {
                    return Err(d.error(
                        "amplitude",
                        format!(
                            "base - amplitude = {} s: the delay would become negative",
                            base - amplitude
                        ),
                    ));
                }
                DelayModel::Sine {
                    base,
                    amplitude,
                    frequency,
                }
            }
            "walk" => {
                let (min, max, max_rate) = (d.f64("min")?, d.f64("max")?, d.f64("max_rate")?);
                let start = d.f64_or("start", 0.5 * (min + max))?;
                if min < 0.0 {
                    return Err(d.error("min", format!("{min} s: a delay cannot be negative")));
                }
                if max < min || !(min..=max).contains(&start) {
                    return Err(d.error("max", "need 0 <= min <= start <= max"));
                }
                if max_rate < 0.0 {
                    return Err(d.error("max_rate", "|dT/dt| bound must be >= 0"));
                }
                DelayModel::Walk {
                    min,
                    max,
                    max_rate,
                    start,
                }
            }
            "network" => DelayModel::Network,
            "trace" => {
                let file = d.str("file")?;
                let text = read(&file).map_err(|e| d.error("file", e))?;
                let points = parse_trace(&text)
                    .map_err(|(line, m)| d.error("file", format!("{file}:{line}: {m}")))?;
                DelayModel::Trace { file, points }
            }
            other => {
                return Err(d.error(
                    "model",
                    format!(
                    "unknown delay model \"{other}\" (known: constant, sine, walk, trace, network)"
                ),
                ))
            }
        };
        d.finish()?;
        m
    } else if s.is_str("delay") {
        match s.str("delay")?.as_str() {
            "network" => DelayModel::Network,
            other => {
                return Err(s.error(
                    "delay",
                    format!("\"{other}\": a delay is a number of seconds, a table with a model, or \"network\" (what the real network takes, nothing injected)"),
                ))
            }
        }
    } else {
        let v = s.f64("delay")?;
        if v < 0.0 {
            return Err(s.error("delay", format!("{v} s: a delay cannot be negative")));
        }
        DelayModel::Constant(v)
    };
    // the longest run is 1e7 s (`graph::check_duration`): a delay beyond it
    // delivers nothing and is a typo
    if delay.max_delay() > MAX_DELAY {
        return Err(s.error(
            "delay",
            format!(
                "up to {:e} s: a delay is at most {MAX_DELAY:e} s (the longest run)",
                delay.max_delay()
            ),
        ));
    }
    let jitter = match s.opt_table("jitter")? {
        None => None,
        Some(j) => {
            let name = j.str("dist")?;
            let dist = JitterDist::parse(&name).ok_or_else(|| {
                j.error(
                    "dist",
                    format!(
                        "unknown distribution \"{name}\" (known: {})",
                        JITTER_DISTS.join(", ")
                    ),
                )
            })?;
            let sigma = j.f64("sigma")?;
            if sigma < 0.0 {
                return Err(j.error("sigma", "a standard deviation must be >= 0"));
            }
            let correlation = j.f64_or("correlation", 0.0)?;
            if !(0.0..1.0).contains(&correlation) {
                return Err(j.error("correlation", format!("{correlation}: must be in [0, 1)")));
            }
            j.finish()?;
            Some(Jitter {
                dist,
                sigma,
                correlation,
            })
        }
    };
    let order = match s.opt_str("order")?.as_deref() {
        None | Some("fifo") => Order::Fifo,
        Some("reorder") => Order::Reorder,
        Some(o) => {
            return Err(s.error(
                "order",
                format!("unknown ordering \"{o}\" (known: fifo, reorder)"),
            ))
        }
    };
    let loss = match s.opt_table("loss")? {
        None => LossModel::None,
        Some(l) => {
            let model = l.str("model")?;
            let m = match model.as_str() {
                "bernoulli" => LossModel::Bernoulli {
                    p: probability(&l, "p")?,
                },
                "gilbert-elliott" => LossModel::GilbertElliott {
                    p: probability(&l, "p")?,
                    r: probability(&l, "r")?,
                    loss_bad: if l.has("loss_bad") {
                        probability(&l, "loss_bad")?
                    } else {
                        1.0
                    },
                    loss_good: if l.has("loss_good") {
                        probability(&l, "loss_good")?
                    } else {
                        0.0
                    },
                },
                other => {
                    return Err(l.error(
                        "model",
                        format!(
                            "unknown loss model \"{other}\" (known: bernoulli, gilbert-elliott)"
                        ),
                    ))
                }
            };
            l.finish()?;
            m
        }
    };
    let duplicate = if s.has("duplicate") {
        probability(s, "duplicate")?
    } else {
        0.0
    };
    let hold_rate = s.opt_f64("hold_rate")?;
    if let Some(f) = hold_rate {
        if f <= 0.0 {
            return Err(s.error("hold_rate", "a sample rate must be > 0 Hz"));
        }
    }
    let fields = |t: &Reader| -> Result<Vec<String>, ConfigError> {
        let f = t.opt_strings("fields")?.unwrap_or_else(|| vec!["q".into()]);
        if f.is_empty() {
            return Err(t.error("fields", "name at least one field"));
        }
        Ok(f)
    };
    let quantize = match s.opt_table("quantize")? {
        None => None,
        Some(q) => {
            let step = q.f64("step")?;
            if step <= 0.0 {
                return Err(q.error("step", "a quantization step must be > 0"));
            }
            let f = fields(&q)?;
            q.finish()?;
            Some(Quantize { step, fields: f })
        }
    };
    let noise = match s.opt_table("noise")? {
        None => None,
        Some(n) => {
            let radius = n.f64("radius")?;
            if radius < 0.0 {
                return Err(n.error("radius", "a noise bound must be >= 0"));
            }
            let f = fields(&n)?;
            n.finish()?;
            Some(Noise { radius, fields: f })
        }
    };
    let energy = s.opt_bool("energy")?.unwrap_or(false);
    Ok(Impairments {
        delay,
        jitter,
        order,
        loss,
        duplicate,
        hold_rate,
        quantize,
        noise,
        energy,
    })
}
