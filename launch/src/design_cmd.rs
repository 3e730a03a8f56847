//! `lagnet design`: the avoidance parameters of Chapters 7-8 and their
//! certificate, for a graph's agents or for bounds given on the command
//! line. The arithmetic is `lagnet::design`; this is the shell.

use crate::CheckArgs;
use clap::Args;
use lagnet::config::{parse_toml, Val};
use lagnet::design::{
    certify7, certify8, corollary_design, design7, design8, Agent7, Agent8, Mode,
};
use lagnet::kinds::avoidance::distances::team_summary;
use lagnet::laws::avoidance::Objective8;
use serde_json::{json, Value};
use std::path::PathBuf;

#[derive(Args, Clone)]
pub struct DesignArgs {
    /// A graph whose avoidance agents to design for (or give --agent ...).
    pub graph: Option<PathBuf>,
    /// Override a graph parameter (as for `lagnet run`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Chapter of the law: 7 (two agents, Section 7.4.2's N-agent sum) or 8.
    #[arg(long, default_value_t = 7)]
    pub chapter: u8,
    /// Chapter 7: cooperative (Theorem 7.3.2) or noncooperative (7.3.1).
    #[arg(long, default_value = "cooperative")]
    pub mode: String,
    /// One agent, as comma-separated key=value. Chapter 7: mu, eta (or k),
    /// R, delta, avoids (true/false), name. Chapter 8: mu, alpha, sigma,
    /// power (delta_i of (8.16)) or beta, lambda (largest eigenvalue of M),
    /// eta, name.
    #[arg(long = "agent", value_name = "K=V,...")]
    pub agents: Vec<String>,
    /// r*: the minimum safe separation (m).
    #[arg(long, default_value_t = 1.0)]
    pub r_star: f64,
    /// epsilon (Chapter 7: r_eps = r + epsilon; Chapter 8: (8.5)-(8.6)).
    #[arg(long, default_value_t = 0.01)]
    pub epsilon: f64,
    /// Grid step of the Chapter 7 minimisation (the print's designs are
    /// the minimisers on a 0.01 grid).
    #[arg(long, default_value_t = 0.01)]
    pub step: f64,
    /// Chapter 8: the sensing bound Delta (m), the detection radius R (m),
    /// and the dimension n.
    #[arg(long)]
    pub delta: Option<f64>,
    #[arg(long = "R")]
    pub big_r: Option<f64>,
    #[arg(long, default_value_t = 2)]
    pub dim: usize,
    /// One JSON object: {parameters, conditions}.
    #[arg(long)]
    pub json: bool,
}

fn kv(s: &str) -> Result<Vec<(String, String)>, String> {
    s.split(',')
        .filter(|p| !p.is_empty())
        .map(|p| {
            p.split_once('=')
                .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
                .ok_or_else(|| format!("--agent {s}: `{p}` is not key=value"))
        })
        .collect()
}

fn num(s: &str, k: &str, v: &str) -> Result<f64, String> {
    let x: f64 = v
        .parse()
        .map_err(|_| format!("--agent {s}: {k} = {v} is not a number"))?;
    if !x.is_finite() {
        return Err(format!("--agent {s}: {k} = {v} is not finite"));
    }
    Ok(x)
}

fn agent7(s: &str, i: usize) -> Result<Agent7, String> {
    let (mut mu, mut eta, mut k, mut big_r, mut delta, mut avoids, mut name) = (
        None,
        None,
        None,
        None,
        None,
        true,
        format!("agent{}", i + 1),
    );
    for (key, v) in kv(s)? {
        match key.as_str() {
            "mu" => mu = Some(num(s, &key, &v)?),
            "eta" => eta = Some(num(s, &key, &v)?),
            "k" => k = Some(num(s, &key, &v)?),
            "R" => big_r = Some(num(s, &key, &v)?),
            "delta" => delta = Some(num(s, &key, &v)?),
            "avoids" => avoids = v == "true",
            "name" => name = v,
            _ => {
                return Err(format!(
                "--agent {s}: unknown key {key} (Chapter 7: mu, eta or k, R, delta, avoids, name)"
            ))
            }
        }
    }
    let mu = mu.ok_or(format!("--agent {s}: mu missing"))?;
    let (eta, k) = match (eta, k) {
        (Some(e), None) => (e, None),
        (None, Some(k)) => (mu / 2.0 / k, None),
        (Some(e), Some(k)) if e >= mu / 2.0 / k - 1e-12 => (e, Some(k)),
        (Some(e), Some(k)) => {
            return Err(format!(
                "--agent {s}: eta = {e} is below mu/(2k) = {} (Lemma 7.2.1)",
                mu / 2.0 / k
            ))
        }
        (None, None) => return Err(format!("--agent {s}: give eta or k (k = mu/(2 eta))")),
    };
    Ok(Agent7 {
        name,
        mu,
        eta,
        big_r: big_r.ok_or(format!("--agent {s}: R missing"))?,
        delta: delta.ok_or(format!("--agent {s}: delta missing"))?,
        avoids,
        k,
    })
}

fn agent8(s: &str, i: usize) -> Result<Agent8, String> {
    let mut m = std::collections::BTreeMap::new();
    let mut name = format!("agent{}", i + 1);
    for (key, v) in kv(s)? {
        if key == "name" {
            name = v;
        } else if ["mu", "alpha", "sigma", "power", "beta", "lambda", "eta"].contains(&key.as_str())
        {
            m.insert(key.clone(), num(s, &key, &v)?);
        } else {
            return Err(format!("--agent {s}: unknown key {key} (Chapter 8: mu, alpha, sigma, power or beta, lambda, eta, name)"));
        }
    }
    let get = |k: &str| m.get(k).copied().ok_or(format!("--agent {s}: {k} missing"));
    let beta = match m.get("beta") {
        Some(b) => *b,
        None => Objective8 {
            alpha: get("alpha")?,
            sigma: get("sigma")?,
            delta: get("power")?,
        }
        .beta(),
    };
    Ok(Agent8 {
        name,
        mu: get("mu")?,
        beta,
        alpha: get("alpha")?,
        lambda_bar: m.get("lambda").copied().unwrap_or(1.0),
        eta: get("eta")?,
    })
}

/// The design and certificate from command-line bounds.
fn from_bounds(a: &DesignArgs) -> Result<Value, String> {
    if a.agents.len() < 2 {
        return Err("lagnet design: give a graph, or at least two --agent".into());
    }
    match a.chapter {
        7 => {
            let mode = match a.mode.as_str() {
                "cooperative" => Mode::Cooperative,
                "noncooperative" => Mode::Noncooperative,
                m => return Err(format!("--mode {m}: cooperative or noncooperative")),
            };
            let agents: Vec<Agent7> = a
                .agents
                .iter()
                .enumerate()
                .map(|(i, s)| agent7(s, i))
                .collect::<Result<_, _>>()?;
            let d = design7(mode, &agents, a.r_star, a.epsilon, a.step)?;
            let pairs: Vec<(usize, f64)> = d
                .agents
                .iter()
                .map(|x| {
                    (
                        agents.iter().position(|g| g.name == x.name).expect("named"),
                        x.r_bar,
                    )
                })
                .collect();
            let conditions = certify7(mode, &agents, a.r_star, d.r, a.epsilon, &pairs);
            let corollaries: Vec<Value> = pairs
                .iter()
                .map(|&(i, _)| {
                    let c = corollary_design(mode, &agents, i, a.r_star, a.epsilon, a.step);
                    json!({
                        "agent": agents[i].name,
                        "corollary": if mode == Mode::Cooperative { "7.3.2" } else { "7.3.1" },
                        "theta": c.map(|x| x.0), "r": c.map(|x| x.1), "r_bar": c.map(|x| x.2),
                    })
                })
                .collect();
            Ok(json!({
                "chapter": 7,
                "mode": mode,
                "parameters": {
                    "r": d.r, "epsilon": d.epsilon, "r_plus_epsilon": d.r_plus_epsilon, "step": d.step,
                    "agents": d.agents,
                    "corollaries": corollaries,
                },
                "conditions": conditions,
            }))
        }
        8 => {
            let agents: Vec<Agent8> = a
                .agents
                .iter()
                .enumerate()
                .map(|(i, s)| agent8(s, i))
                .collect::<Result<_, _>>()?;
            let delta = a.delta.ok_or("--chapter 8 needs --delta")?;
            let big_r = a.big_r.ok_or("--chapter 8 needs --R")?;
            let d = design8(&agents, a.dim, a.epsilon, delta, big_r, None)?;
            let conditions = certify8(&agents, &d, a.dim, a.r_star);
            let crowd = lagnet::design::crowd_bound8(
                &agents, a.dim, a.epsilon, delta, big_r, None, a.r_star,
            );
            Ok(json!({
                "chapter": 8,
                "crowd_bound": lagnet::kinds::avoidance::n_agents::crowd_json(&crowd, agents.len()),
                "parameters": {
                    "r": d.r, "h": d.h, "L": d.l, "epsilon": d.epsilon, "delta": d.delta,
                    "R": d.big_r, "R_delta": d.r_delta, "h_low": d.h_low, "h_high": d.h_high,
                    "agents": d.agents,
                },
                "conditions": conditions,
            }))
        }
        c => Err(format!("--chapter {c}: 7 or 8")),
    }
}

/// A graph's design: loaded with every avoidance node set to certify =
/// "warn", so that a failing certificate is shown rather than refused.
fn from_graph(path: &PathBuf, a: &DesignArgs) -> Result<Value, String> {
    let p = path.to_string_lossy().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{p}: {e}"))?;
    let tree = parse_toml(&p, &text).map_err(|e| e.to_string())?;
    let mut set = a.set.clone();
    if let Val::Table(t) = &tree.val {
        if let Some(Val::Table(nodes)) = t.get("nodes").map(|n| &n.val) {
            for (name, n) in nodes {
                if let Val::Table(f) = &n.val {
                    if matches!(f.get("law").map(|l| &l.val), Some(Val::Str(l)) if l == "avoidance" || l == "avoidance-n")
                    {
                        set.push(format!("{name}.certify=warn"));
                    }
                }
            }
        }
    }
    let g = crate::load(
        &CheckArgs {
            graph: path.clone(),
            set,
        },
        None,
        None,
        None,
    )?;
    let s = team_summary(&g.nodes, g.net_bounds())?;
    // the same shape as from bounds: the global parameters, and per agent
    let mut parameters = s["parameters"].clone();
    parameters["agents"] = s["agents"].clone();
    Ok(json!({
        "graph": p,
        "law": s["law"],
        "chapter": s["chapter"],
        "mode": s["mode"],
        "parameters": parameters,
        "conditions": s["conditions"],
        "crowd_bound": s["crowd_bound"],
    }))
}

fn print_conditions(c: &[Value]) {
    for x in c {
        let holds = x["holds"] == true;
        println!(
            "  [{}] {}: {} vs {}",
            if holds { "pass" } else { "FAIL" },
            x["name"].as_str().unwrap_or(""),
            x["lhs"]
                .as_f64()
                .map_or("n/a".into(), |v| format!("{v:.6}")),
            x["rhs"]
                .as_f64()
                .map_or("n/a".into(), |v| format!("{v:.6}")),
        );
    }
}

/// The crowd bound's line: the largest team the parameters allow, what
/// binds, and the team's own size.
fn print_crowd(c: &Value) {
    if c.is_null() {
        return;
    }
    let n = c["n"].as_u64().unwrap_or(0);
    let theorem = c["theorem"].as_str().unwrap_or("");
    match c["largest_n"].as_u64() {
        Some(m) => println!(
            "crowd bound (Theorem {theorem}): N <= {m}{}; this graph has N = {n}{}",
            if c["capped_at"].is_null() {
                ""
            } else {
                " (searched no further)"
            },
            if c["above"] == true { ", above it" } else { "" }
        ),
        None => println!(
            "crowd bound (Theorem {theorem}): no team, not even N = 2; this graph has N = {n}"
        ),
    }
    if let Some(b) = c["binding"].as_array().filter(|b| !b.is_empty()) {
        let names: Vec<&str> = b.iter().filter_map(Value::as_str).collect();
        println!("  binding at the next N: {}", names.join("; "));
    }
    let at = &c["theorem_8_4_1_at_this_sensing"];
    if !at.is_null() {
        println!(
            "  Theorem 8.4.1 at this sensing (R = {}, Delta = {:.4}; conditions i-ii, eps -> 1): N <= {}",
            at["detection_radius"],
            at["delta"].as_f64().unwrap_or(f64::NAN),
            at["largest_n"]
        );
        if let Some(b) = at["binding"].as_array().filter(|b| !b.is_empty()) {
            let names: Vec<&str> = b.iter().filter_map(Value::as_str).collect();
            println!("    binding: {}", names.join("; "));
        }
    }
}

/// Exit code 0 when every condition holds, 1 when one fails.
pub fn design(a: &DesignArgs) -> Result<u8, String> {
    let v = match &a.graph {
        Some(g) => from_graph(g, a)?,
        None => from_bounds(a)?,
    };
    let conditions: Vec<Value> = v["conditions"].as_array().cloned().unwrap_or_default();
    let ok = conditions.iter().all(|c| c["holds"] == true);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&v).expect("json"));
    } else {
        println!("design (Chapter {}):", v["chapter"]);
        println!(
            "{}",
            serde_json::to_string_pretty(&v["parameters"]).expect("json")
        );
        println!("certificate:");
        print_conditions(&conditions);
        print_crowd(&v["crowd_bound"]);
        let failed: Vec<&Value> = conditions.iter().filter(|c| c["holds"] != true).collect();
        println!(
            "{}",
            if failed.is_empty() {
                "every condition holds".to_string()
            } else {
                format!("{} condition(s) fail", failed.len())
            }
        );
    }
    Ok(if ok { 0 } else { 1 })
}
