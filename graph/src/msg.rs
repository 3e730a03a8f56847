//! The one envelope every topic carries, and its typed bodies.
//!
//! Wire format: bincode 2 (standard configuration) of [`Envelope`]. The
//! first field is the schema version, so a receiver can refuse a message
//! from a binary built against another schema before it decodes the body.

use serde::{Deserialize, Serialize};

mod fast;
use std::collections::BTreeMap;

/// Bumped whenever [`Envelope`] or [`Body`] changes shape.
pub const SCHEMA_VERSION: u16 = 9;

/// First four bytes of every envelope on the wire: tells a lagnet message
/// from arbitrary bytes before the version is even looked at.
pub const MAGIC: [u8; 4] = *b"LGNT";

/// Largest encoded envelope a port accepts (bytes).
pub const MAX_MESSAGE_BYTES: usize = 4096;

/// The envelope: who sent what, when it was sampled, when it is due.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    pub magic: [u8; 4],
    pub version: u16,
    /// The run the message belongs to ([`run_tag`] of its run id; 0 for
    /// one made outside a run: `sim`, tools). A node of a run refuses a
    /// message with another run's tag, whatever key it came on.
    pub run: u32,
    /// Sequence number per (sender, port), starting at 0.
    pub seq: u64,
    /// Name of the node that produced the sample (shared: a node stamps
    /// every message with the same name, and a copy costs no allocation).
    pub sender: std::sync::Arc<str>,
    /// Simulation time (s) at which the sample was taken.
    pub stamp: f64,
    /// Simulation time (s) at which a channel scheduled its delivery; equal
    /// to `stamp` until a channel forwards it.
    pub due: f64,
    /// Number of channel hops so far.
    pub hops: u8,
    pub body: Body,
}

/// Typed message bodies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Body {
    /// Plant output: state and the wave it was applying at `stamp` (echoed
    /// so the controller can decode v without knowing the delays, (3.41)).
    /// `f` is the environment force the plant's sensor reads (zero in free
    /// motion). `b` is the wave impedance the applied wave was encoded with:
    /// one entry (a scalar b, Chapter 3) or one per coordinate (a diagonal
    /// b_i, Chapter 4); empty before any wave arrived. `e` is the energy
    /// the plant has put into the returning line, ½Σ|v|²h with v from
    /// (3.11) (`laws::passivity`; 0 for a plant driven by torques).
    /// `line` is the plant's view of the wave line it receives, after the
    /// tick that applied `w` (see [`LINE_FIELDS`]); empty for a plant
    /// driven by torques.
    State {
        q: Vec<f64>,
        qd: Vec<f64>,
        w: Vec<f64>,
        b: Vec<f64>,
        f: Vec<f64>,
        e: f64,
        line: Vec<f64>,
    },
    /// Wave variable with the impedance it was encoded with: τ = √(2b) w
    /// ((3.10), (4.11)); `b` has one entry or one per coordinate. `q_hat` is
    /// the plant configuration the controller last measured, echoed for
    /// plants whose input map depends on it ((4.30)); empty otherwise. `e`
    /// is the sender's cumulative wave energy ½Σ|w|²h including this
    /// sample (`laws::passivity`).
    Wave {
        w: Vec<f64>,
        b: Vec<f64>,
        q_hat: Vec<f64>,
        e: f64,
    },
    /// Direct torque command.
    Torque { tau: Vec<f64> },
    /// Desired configuration q_d.
    Reference { q_d: Vec<f64> },
    /// MRRC controller internals, for recording and metrics.
    MrrcMonitor {
        q_m: Vec<f64>,
        qd_m: Vec<f64>,
        q_md: Vec<f64>,
        q_d: Vec<f64>,
        v: Vec<f64>,
        v_m: Vec<f64>,
        energy: Vec<f64>,
        /// The returning line as the controller received it ([`LINE_FIELDS`]).
        line: Vec<f64>,
    },
    /// Multi-agent MRRC internals (Chapter 4): the reference model, q_d,
    /// and per agent (concatenated, agent by agent) q_md_i and τ_m_i.
    FormationMonitor {
        q_m: Vec<f64>,
        qd_m: Vec<f64>,
        q_d: Vec<f64>,
        q_md: Vec<f64>,
        tau_m: Vec<f64>,
        /// The returning line of each agent ([`LINE_FIELDS`], agent by agent).
        line: Vec<f64>,
    },
    /// Formation errors per agent, from the true states (Figs 4.5-4.6):
    /// ‖(x_d + γ_i1, y_d + γ_i2) - (x_i, y_i)‖ and |φ_d + γ_i3 - φ_i|,
    /// and where each agent should be, (x_d + γ_i1, y_d + γ_i2) (the
    /// desired formation the xy figures draw).
    FormationErrors {
        position: Vec<f64>,
        heading: Vec<f64>,
        desired_x: Vec<f64>,
        desired_y: Vec<f64>,
    },
    /// Wave energy stored in each route of a channel, (3.15)/(5.13).
    ChannelEnergy { stored: Vec<f64> },
    /// Teleoperation wave (u_m or v_s) with the diagonal impedance it was
    /// encoded with (b_m(t) travels with u_m, (5.16)) and, from the slave,
    /// its contact-force reading f_s; `e` is the sender's cumulative wave
    /// energy ½Σ|wave|²h including this sample.
    TeleopWave {
        wave: Vec<f64>,
        b: Vec<f64>,
        force: Vec<f64>,
        e: f64,
    },
    /// One side of a teleoperator, for recording and metrics: robot state,
    /// the operator's (master) or environment's (slave) force, the
    /// coordination torque τ, the impedance, and the other side's force as
    /// it arrived (master: f_s(t - T_s)).
    TeleopMonitor {
        q: Vec<f64>,
        qd: Vec<f64>,
        f: Vec<f64>,
        tau: Vec<f64>,
        b: Vec<f64>,
        f_remote: Vec<f64>,
        /// The line from the other side as received ([`LINE_FIELDS`]).
        line: Vec<f64>,
    },
    /// An avoidance controller's tick (Chapters 7-8): the input applied u
    /// (before the mass), its objective and avoidance parts, its own
    /// position as measured and where it sensed each other agent
    /// (n coordinates per agent, in the order of its `others` input), and
    /// its radii [r, r̄_i, R_i] (avoidance, conflict, detection; r̄_i = 0
    /// for an agent that does not avoid), for the figures' circles, and
    /// ‖q_i - q_i^d‖ (Figs 8.4, 8.7).
    AvoidanceMonitor {
        u: Vec<f64>,
        u_o: Vec<f64>,
        u_a: Vec<f64>,
        own: Vec<f64>,
        sensed: Vec<f64>,
        radii: Vec<f64>,
        goal_error: Vec<f64>,
    },
    /// The distances between every pair of agents (i < j, in order) from
    /// their true states, and the avoidance radius r (Figs 7.5, 7.7, 8.3).
    Distances { d: Vec<f64>, r: Vec<f64> },
    /// The master side of an SMMS teleoperator to one slave (Chapter 6):
    /// the virtual helicopter's q_v, q̇_v and the slave's formation offset
    /// γ_i, all sampled at `stamp` (so the slave applies γ_i(t - T_mi)).
    Coordination {
        q: Vec<f64>,
        qd: Vec<f64>,
        gamma: Vec<f64>,
    },
    /// The SMMS master node's tick: the haptic device q_m, q̇_m, the
    /// virtual helicopter q_v, q̇_v, the operator's force f_h and the
    /// coupling's force on the device f_c, the operator's reference, and
    /// the commanded offsets γ_1..γ_N (concatenated).
    SmmsMaster {
        q_m: Vec<f64>,
        qd_m: Vec<f64>,
        q_v: Vec<f64>,
        qd_v: Vec<f64>,
        f_h: Vec<f64>,
        f_c: Vec<f64>,
        reference: Vec<f64>,
        gamma: Vec<f64>,
    },
    /// An SMMS slave controller's tick: the coordination input (6.8), the
    /// avoidance input (6.23), its position as sensed and the velocity it
    /// estimated from it, q_v, γ_i as they arrived, and its radii [r, R]
    /// (for the figures' circles).
    SmmsSlave {
        tau: Vec<f64>,
        u_a: Vec<f64>,
        own: Vec<f64>,
        qd: Vec<f64>,
        q_v: Vec<f64>,
        gamma: Vec<f64>,
        radii: Vec<f64>,
    },
    /// SMMS errors from the true states (Figs 6.7, 6.9, 6.11): |e_cf|, the
    /// formation's centre, |e_γi| per slave, the distance of every pair of
    /// slaves (i < j) and each slave's distance to its nearest obstacle.
    SmmsErrors {
        e_cf: Vec<f64>,
        centre: Vec<f64>,
        e_gamma: Vec<f64>,
        d_agents: Vec<f64>,
        d_obstacles: Vec<f64>,
    },
    /// A node's own status, published on `_status/<node>` about twice a
    /// wall second for `lagnet top` (not a graph output: not recorded,
    /// read by no node). `values` in the order of [`STATUS_FIELDS`].
    NodeStatus { values: Vec<f64> },
    /// A message of a kind defined outside lagnet (a user's crate, an
    /// external node in another language): its type name (`kind`, a name
    /// like `pd_monitor`: the recording's schema is
    /// `lagnet_msgs/msg/PdMonitor`) and its named fields, each a vector of
    /// numbers. It describes itself, so recording, export, `lagnet echo`,
    /// the live view, figures and metrics read it as they read lagnet's own
    /// bodies; the kind declares the same layout for `lagnet check`
    /// ([`MessageDecl`]). Build it with [`Body::fields_message`], which
    /// checks the names and sizes the decoder enforces.
    Fields { kind: String, fields: Vec<Field> },
}

/// Where a field of a body lives ([`Body::from_named`], [`FlatBody`]).
#[derive(Default)]
enum Slot<'a> {
    Vec(&'a mut Vec<f64>),
    Scalar(&'a mut f64),
    #[default]
    None,
}

/// A body's fields as places to write, in the order of [`Body::fields`],
/// held inline.
#[derive(Default)]
struct Slots<'a> {
    items: [Slot<'a>; MAX_FIELDS],
    len: usize,
}

/// `slots![v a, s b, ...]`: the [`Slots`] of vector fields (`v`) and
/// scalars (`s`), in this order.
macro_rules! slots {
    ($($how:ident $x:expr),* $(,)?) => {{
        let mut out = Slots::default();
        let mut k = 0;
        $(
            out.items[k] = slots!(@ $how $x);
            k += 1;
        )*
        out.len = k;
        out
    }};
    (@ v $x:expr) => { Slot::Vec($x) };
    (@ s $x:expr) => { Slot::Scalar($x) };
}

/// One named field of a [`Body::Fields`] message: a vector of numbers (a
/// scalar is a vector of one; its column is `name[0]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Field {
    pub name: String,
    pub values: Vec<f64>,
}

/// The longest message type or field name of a [`Body::Fields`] message.
pub const MAX_FIELD_NAME: usize = 64;

/// A message type or field name: 1 to 64 lowercase letters, digits or
/// '_', starting with a letter.
pub fn valid_field_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= MAX_FIELD_NAME
        && s.starts_with(|c: char| c.is_ascii_lowercase())
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
}

/// What a kind declares of a message it publishes on a port: its type
/// name and its fields, in order (a field's length where the kind knows it
/// before the run). `lagnet check` validates every figure against it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MessageDecl {
    pub kind: String,
    pub fields: Vec<FieldDecl>,
}

/// One declared field: name, length when known, and its unit where one
/// applies (free text, for the reader: "rad", "N m", ...). `scalar` marks
/// the few fields of lagnet's own bodies written as one column `name`
/// (a state's `b` and `e`); every other field's columns are `name[i]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldDecl {
    pub name: String,
    pub len: Option<usize>,
    #[serde(default)]
    pub scalar: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unit: Option<String>,
}

impl FieldDecl {
    /// A vector field of `len` numbers (None: known at run time only).
    pub fn vector(name: &str, len: Option<usize>) -> Self {
        Self {
            name: name.into(),
            len,
            scalar: false,
            unit: None,
        }
    }
    /// The same field with a unit.
    pub fn unit(mut self, unit: &str) -> Self {
        self.unit = Some(unit.into());
        self
    }
}

/// The envelope's own columns, valid in every figure and before a body's.
pub const HEADER_COLUMNS: [&str; 4] = ["t", "seq", "stamp", "due"];

impl MessageDecl {
    /// The declaration of one of lagnet's own bodies (`kind` as
    /// [`Body::kind`] names it): its field names, lengths unknown.
    pub fn of_body(kind: &str) -> Option<Self> {
        let proto = Body::prototype(kind)?;
        let fields = proto
            .fields()
            .iter()
            .map(|(n, _)| {
                // a field lagnet writes as one column `name` when it has one entry
                let scalar = column_names(kind, &[(n, 1)])
                    .first()
                    .is_some_and(|c| c == n);
                FieldDecl {
                    name: n.to_string(),
                    len: scalar.then_some(1),
                    scalar,
                    unit: None,
                }
            })
            .collect();
        Some(Self {
            kind: kind.into(),
            fields,
        })
    }

    /// Does a message of this declaration have column `col` (`t`, `q[1]`,
    /// a scalar's `e`)? `Err` says why not, naming what it has.
    pub fn check_column(&self, col: &str) -> Result<(), String> {
        if HEADER_COLUMNS.contains(&col) {
            return Ok(());
        }
        let (name, index) = match col.split_once('[') {
            Some((n, rest)) => match rest.strip_suffix(']').and_then(|i| i.parse::<usize>().ok()) {
                Some(i) => (n, Some(i)),
                None => return Err(format!("\"{col}\" is not a column (`name` or `name[i]`)")),
            },
            None => (col, None),
        };
        let known = || {
            self.fields
                .iter()
                .map(|f| {
                    if f.scalar {
                        f.name.clone()
                    } else {
                        format!("{}[..]", f.name)
                    }
                })
                .collect::<Vec<_>>()
                .join(", ")
        };
        let Some(f) = self.fields.iter().find(|f| f.name == name) else {
            return Err(format!(
                "a {} message has no field \"{name}\" (its fields: t, seq, stamp, due, {})",
                self.kind,
                known()
            ));
        };
        match (f.scalar, index) {
            // one of lagnet's scalars: `b` when it has one entry, `b[i]`
            // when a kind sends one per coordinate
            (true, _) => Ok(()),
            (false, None) => Err(format!(
                "{name} of a {} message is a vector: write \"{name}[i]\"",
                self.kind
            )),
            (false, Some(i)) => match f.len {
                Some(n) if i >= n => Err(format!(
                    "{name} of a {} message has {n} entries ({name}[0] .. {name}[{}])",
                    self.kind,
                    n.saturating_sub(1)
                )),
                _ => Ok(()),
            },
        }
    }
}

/// What a receiving end reports of each wave line it reads, in the `line`
/// field of its state or monitor (one group per line, in this order):
/// E_rx = energy received - energy output (J, the certificate of
/// `laws::passivity`), the energy its remedy took out so far (J), the
/// measured delay of the newest sample (s; NaN before the first) and this
/// tick's gain |y|/|held|.
pub const LINE_FIELDS: [&str; 4] = ["stored", "dissipated", "delay", "gain"];

/// The layout of [`Body::NodeStatus`]: the process id; wall seconds since
/// the run's epoch; the node's simulated time; ticks run and those that
/// started more than a period late (overruns: missed deadlines); its tick
/// period (s simulated; 0 for an event-driven node); CPU seconds of its
/// thread; messages sent on all its outputs; its inputs: how many, how many
/// are stale now, the age (simulated s; 0 for a sample not yet due) of the
/// oldest newest sample over its inputs (-1: that input has received
/// nothing) and which input that is (-1: the node has none), messages
/// received, late and refused, in total.
pub const STATUS_FIELDS: [&str; 15] = [
    "pid",
    "wall_s",
    "t",
    "ticks",
    "overruns",
    "period_s",
    "cpu_s",
    "sent",
    "inputs",
    "inputs_stale",
    "oldest_input_age_s",
    "oldest_input",
    "received",
    "late",
    "refused",
];

/// The run-relative key on which node `node` publishes its status.
pub fn status_key(node: &str) -> String {
    format!("_status/{node}")
}

/// Why a received message was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum DecodeError {
    /// The bytes are not an envelope of any known shape.
    Malformed(String),
    /// Another schema version (wire-format skew between binaries).
    Version { got: u16, want: u16 },
    /// A field carries NaN or ±∞.
    NonFinite { field: String },
    /// Oversized payload.
    TooLarge(usize),
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DecodeError::Malformed(e) => write!(f, "malformed message: {e}"),
            DecodeError::Version { got, want } => {
                write!(f, "schema version {got}, expected {want}")
            }
            DecodeError::NonFinite { field } => write!(f, "non-finite value in field {field}"),
            DecodeError::TooLarge(n) => {
                write!(f, "message of {n} bytes exceeds {MAX_MESSAGE_BYTES}")
            }
        }
    }
}

/// Most named fields a body has.
pub const MAX_FIELDS: usize = 16;

/// The named fields of a body (see [`Body::fields`]), held inline: the
/// recorders ask for them once per message, so they allocate nothing.
#[derive(Debug, Clone, Copy)]
pub struct Fields<'a> {
    items: [(&'a str, &'a [f64]); MAX_FIELDS],
    len: usize,
}

impl<'a> Fields<'a> {
    fn of(items: &[(&'a str, &'a [f64])]) -> Self {
        // a body with more fields is a compile-time fact that the
        // msg tests (every body's columns) would catch at once
        assert!(items.len() <= MAX_FIELDS, "raise MAX_FIELDS");
        let mut out = Fields {
            items: [("", &[]); MAX_FIELDS],
            len: items.len(),
        };
        out.items[..items.len()].copy_from_slice(items);
        out
    }
}

impl<'a> std::ops::Deref for Fields<'a> {
    type Target = [(&'a str, &'a [f64])];
    fn deref(&self) -> &Self::Target {
        &self.items[..self.len]
    }
}

impl<'a> IntoIterator for Fields<'a> {
    type Item = (&'a str, &'a [f64]);
    type IntoIter = std::iter::Take<std::array::IntoIter<Self::Item, MAX_FIELDS>>;
    fn into_iter(self) -> Self::IntoIter {
        self.items.into_iter().take(self.len)
    }
}

macro_rules! fields {
    ($(($n:expr, $v:expr)),* $(,)?) => {
        Fields::of(&[$(($n, $v.as_slice())),*])
    };
}

impl Body {
    /// Short name of the body type, used in CSV headers and logs.
    pub fn kind(&self) -> &str {
        match self {
            Body::State { .. } => "state",
            Body::Wave { .. } => "wave",
            Body::Torque { .. } => "torque",
            Body::Reference { .. } => "reference",
            Body::MrrcMonitor { .. } => "mrrc_monitor",
            Body::FormationMonitor { .. } => "formation_monitor",
            Body::FormationErrors { .. } => "formation_errors",
            Body::ChannelEnergy { .. } => "channel_energy",
            Body::TeleopWave { .. } => "teleop_wave",
            Body::TeleopMonitor { .. } => "teleop_monitor",
            Body::AvoidanceMonitor { .. } => "avoidance_monitor",
            Body::Distances { .. } => "distances",
            Body::Coordination { .. } => "coordination",
            Body::SmmsMaster { .. } => "smms_master",
            Body::SmmsSlave { .. } => "smms_slave",
            Body::SmmsErrors { .. } => "smms_errors",
            Body::NodeStatus { .. } => "node_status",
            Body::Fields { kind, .. } => kind,
        }
    }

    /// Named numeric fields of the body, in a fixed order; vectors are
    /// flattened as `name[i]`. Used by the recorder and the metrics.
    pub fn fields(&self) -> Fields<'_> {
        match self {
            Body::State {
                q,
                qd,
                w,
                b,
                f,
                e,
                line,
            } => Fields::of(&[
                ("q", q.as_slice()),
                ("qd", qd.as_slice()),
                ("w", w.as_slice()),
                ("b", b.as_slice()),
                ("f", f.as_slice()),
                ("e", std::slice::from_ref(e)),
                ("line", line.as_slice()),
            ]),
            Body::Wave { w, b, q_hat, e } => Fields::of(&[
                ("w", w.as_slice()),
                ("b", b.as_slice()),
                ("q_hat", q_hat.as_slice()),
                ("e", std::slice::from_ref(e)),
            ]),
            Body::Torque { tau } => fields![("tau", tau)],
            Body::Reference { q_d } => fields![("q_d", q_d)],
            Body::MrrcMonitor {
                q_m,
                qd_m,
                q_md,
                q_d,
                v,
                v_m,
                energy,
                line,
            } => fields![
                ("q_m", q_m),
                ("qd_m", qd_m),
                ("q_md", q_md),
                ("q_d", q_d),
                ("v", v),
                ("v_m", v_m),
                ("energy", energy),
                ("line", line),
            ],
            Body::ChannelEnergy { stored } => fields![("stored", stored)],
            Body::FormationErrors {
                position,
                heading,
                desired_x,
                desired_y,
            } => fields![
                ("position", position),
                ("heading", heading),
                ("desired_x", desired_x),
                ("desired_y", desired_y),
            ],
            Body::FormationMonitor {
                q_m,
                qd_m,
                q_d,
                q_md,
                tau_m,
                line,
            } => fields![
                ("q_m", q_m),
                ("qd_m", qd_m),
                ("q_d", q_d),
                ("q_md", q_md),
                ("tau_m", tau_m),
                ("line", line),
            ],
            Body::TeleopWave { wave, b, force, e } => Fields::of(&[
                ("wave", wave.as_slice()),
                ("b", b.as_slice()),
                ("force", force.as_slice()),
                ("e", std::slice::from_ref(e)),
            ]),
            Body::AvoidanceMonitor {
                u,
                u_o,
                u_a,
                own,
                sensed,
                radii,
                goal_error,
            } => fields![
                ("u", u),
                ("u_o", u_o),
                ("u_a", u_a),
                ("own", own),
                ("sensed", sensed),
                ("radii", radii),
                ("goal_error", goal_error),
            ],
            Body::Distances { d, r } => fields![("d", d), ("r", r)],
            Body::Coordination { q, qd, gamma } => fields![("q", q), ("qd", qd), ("gamma", gamma)],
            Body::SmmsMaster {
                q_m,
                qd_m,
                q_v,
                qd_v,
                f_h,
                f_c,
                reference,
                gamma,
            } => fields![
                ("q_m", q_m),
                ("qd_m", qd_m),
                ("q_v", q_v),
                ("qd_v", qd_v),
                ("f_h", f_h),
                ("f_c", f_c),
                ("reference", reference),
                ("gamma", gamma),
            ],
            Body::SmmsSlave {
                tau,
                u_a,
                own,
                qd,
                q_v,
                gamma,
                radii,
            } => fields![
                ("tau", tau),
                ("u_a", u_a),
                ("own", own),
                ("qd", qd),
                ("q_v", q_v),
                ("gamma", gamma),
                ("radii", radii),
            ],
            Body::NodeStatus { values } => fields![("values", values)],
            Body::Fields { fields, .. } => {
                let mut out = Fields {
                    items: [("", &[]); MAX_FIELDS],
                    len: fields.len().min(MAX_FIELDS),
                };
                for (slot, f) in out.items.iter_mut().zip(fields) {
                    *slot = (f.name.as_str(), f.values.as_slice());
                }
                out
            }
            Body::SmmsErrors {
                e_cf,
                centre,
                e_gamma,
                d_agents,
                d_obstacles,
            } => fields![
                ("e_cf", e_cf),
                ("centre", centre),
                ("e_gamma", e_gamma),
                ("d_agents", d_agents),
                ("d_obstacles", d_obstacles),
            ],
            Body::TeleopMonitor {
                q,
                qd,
                f,
                tau,
                b,
                f_remote,
                line,
            } => {
                fields![
                    ("q", q),
                    ("qd", qd),
                    ("f", f),
                    ("tau", tau),
                    ("b", b),
                    ("f_remote", f_remote),
                    ("line", line),
                ]
            }
        }
    }

    /// Mutable access to a named numeric field (channel impairments:
    /// quantization and noise on e.g. `q`).
    pub fn field_mut(&mut self, name: &str) -> Option<&mut Vec<f64>> {
        match (self, name) {
            (Body::State { q, .. }, "q") => Some(q),
            (Body::State { qd, .. }, "qd") => Some(qd),
            (Body::State { w, .. }, "w") | (Body::Wave { w, .. }, "w") => Some(w),
            (Body::Torque { tau }, "tau") => Some(tau),
            (Body::Reference { q_d }, "q_d") => Some(q_d),
            (Body::State { f, .. }, "f") => Some(f),
            (Body::Coordination { q, .. }, "q") => Some(q),
            (Body::Coordination { qd, .. }, "qd") => Some(qd),
            (Body::TeleopWave { force, .. }, "force") => Some(force),
            _ => None,
        }
    }

    /// CSV column names for this body.
    pub fn columns(&self) -> Vec<String> {
        self.field_columns()
            .into_iter()
            .flat_map(|(_, cols)| cols)
            .collect()
    }

    /// Each field's name and its columns, in the order of
    /// [`Body::fields`]: `q[0]`, `q[1]`, ... (and a lone `b` or `e` of
    /// a state or a wave as itself, [`column_names`]).
    pub fn field_columns(&self) -> Vec<(&str, Vec<String>)> {
        if let Body::Fields { fields, .. } = self {
            return fields
                .iter()
                .map(|f| {
                    let cols = (0..f.values.len())
                        .map(|i| format!("{}[{i}]", f.name))
                        .collect();
                    (f.name.as_str(), cols)
                })
                .collect();
        }
        let kind = self.kind();
        self.fields()
            .iter()
            .map(|(name, v)| (*name, column_names(kind, &[(name, v.len())])))
            .collect()
    }

    /// A [`Body::Fields`] message of type `kind` with `fields` (name,
    /// values), or why the decoder would refuse it: names (1-64 of a-z,
    /// 0-9, '_', from a letter), distinct field names, at most
    /// [`MAX_FIELDS`] fields.
    pub fn fields_message(kind: &str, fields: Vec<(String, Vec<f64>)>) -> Result<Body, String> {
        let b = Body::Fields {
            kind: kind.into(),
            fields: fields
                .into_iter()
                .map(|(name, values)| Field { name, values })
                .collect(),
        };
        b.check_shape()?;
        Ok(b)
    }

    /// A body from its type name and named fields, as an external node
    /// writes it (`docs/protocol.md`): one of lagnet's own (`state`,
    /// `wave`, ...: every field of the type, a scalar such as `e` as a
    /// vector of one) or, for any other type name, a [`Body::Fields`]
    /// message. `Err` names the field that is missing, unknown or
    /// misshapen.
    pub fn from_named(kind: &str, fields: Vec<(String, Vec<f64>)>) -> Result<Body, String> {
        let Some(mut proto) = Body::prototype(kind) else {
            return Body::fields_message(kind, fields);
        };
        let wanted: Vec<String> = proto.fields().iter().map(|(n, _)| n.to_string()).collect();
        let mut given: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        for (n, v) in fields {
            if !wanted.contains(&n) {
                return Err(format!(
                    "a {kind} has no field {n} (its fields: {})",
                    wanted.join(", ")
                ));
            }
            if given.insert(n.clone(), v).is_some() {
                return Err(format!("{kind}: field {n} twice"));
            }
        }
        for (n, slot) in wanted.iter().zip(proto.slots_mut().items) {
            let Some(v) = given.remove(n) else {
                return Err(format!(
                    "a {kind} needs field {n} (its fields: {})",
                    wanted.join(", ")
                ));
            };
            match slot {
                Slot::Vec(x) => *x = v,
                Slot::Scalar(x) => match v.as_slice() {
                    [one] => *x = *one,
                    _ => {
                        return Err(format!(
                            "{kind}: {n} is a scalar: give one value, not {}",
                            v.len()
                        ))
                    }
                },
                Slot::None => return Err(format!("{kind}: field {n} cannot be set")),
            }
        }
        Ok(proto)
    }

    /// Where each field of this body lives, in the order of
    /// [`Body::fields`] (a test holds the two lists to each other).
    fn slots_mut(&mut self) -> Slots<'_> {
        use Body::*;
        match self {
            State {
                q,
                qd,
                w,
                b,
                f,
                e,
                line,
            } => slots![v q, v qd, v w, v b, v f, s e, v line],
            Wave { w, b, q_hat, e } => slots![v w, v b, v q_hat, s e],
            Torque { tau } => slots![v tau],
            Reference { q_d } => slots![v q_d],
            MrrcMonitor {
                q_m,
                qd_m,
                q_md,
                q_d,
                v,
                v_m,
                energy,
                line,
            } => slots![v q_m, v qd_m, v q_md, v q_d, v v, v v_m, v energy, v line],
            ChannelEnergy { stored } => slots![v stored],
            FormationErrors {
                position,
                heading,
                desired_x,
                desired_y,
            } => slots![v position, v heading, v desired_x, v desired_y],
            FormationMonitor {
                q_m,
                qd_m,
                q_d,
                q_md,
                tau_m,
                line,
            } => slots![v q_m, v qd_m, v q_d, v q_md, v tau_m, v line],
            TeleopWave { wave, b, force, e } => slots![v wave, v b, v force, s e],
            AvoidanceMonitor {
                u,
                u_o,
                u_a,
                own,
                sensed,
                radii,
                goal_error,
            } => slots![v u, v u_o, v u_a, v own, v sensed, v radii, v goal_error],
            Distances { d, r } => slots![v d, v r],
            Coordination { q, qd, gamma } => slots![v q, v qd, v gamma],
            SmmsMaster {
                q_m,
                qd_m,
                q_v,
                qd_v,
                f_h,
                f_c,
                reference,
                gamma,
            } => slots![v q_m, v qd_m, v q_v, v qd_v, v f_h, v f_c, v reference, v gamma],
            SmmsSlave {
                tau,
                u_a,
                own,
                qd,
                q_v,
                gamma,
                radii,
            } => slots![v tau, v u_a, v own, v qd, v q_v, v gamma, v radii],
            NodeStatus { values } => slots![v values],
            Fields { fields, .. } => {
                let mut out = Slots {
                    len: fields.len().min(MAX_FIELDS),
                    ..Slots::default()
                };
                for (slot, f) in out.items.iter_mut().zip(fields) {
                    *slot = Slot::Vec(&mut f.values);
                }
                out
            }
            SmmsErrors {
                e_cf,
                centre,
                e_gamma,
                d_agents,
                d_obstacles,
            } => slots![v e_cf, v centre, v e_gamma, v d_agents, v d_obstacles],
            TeleopMonitor {
                q,
                qd,
                f,
                tau,
                b,
                f_remote,
                line,
            } => slots![v q, v qd, v f, v tau, v b, v f_remote, v line],
        }
    }

    /// Which of [`BODY_KINDS`] this body is (`None`: the open
    /// [`Body::Fields`]).
    pub fn kind_index(&self) -> Option<usize> {
        use Body::*;
        Some(match self {
            State { .. } => 0,
            Wave { .. } => 1,
            Torque { .. } => 2,
            Reference { .. } => 3,
            MrrcMonitor { .. } => 4,
            FormationMonitor { .. } => 5,
            FormationErrors { .. } => 6,
            ChannelEnergy { .. } => 7,
            TeleopWave { .. } => 8,
            TeleopMonitor { .. } => 9,
            AvoidanceMonitor { .. } => 10,
            Distances { .. } => 11,
            Coordination { .. } => 12,
            SmmsMaster { .. } => 13,
            SmmsSlave { .. } => 14,
            SmmsErrors { .. } => 15,
            NodeStatus { .. } => 16,
            Fields { .. } => return None,
        })
    }

    /// The shape rules of [`Body::fields_message`] (every other body is
    /// shaped by its type).
    pub fn check_shape(&self) -> Result<(), String> {
        let Body::Fields { kind, fields } = self else {
            return Ok(());
        };
        if !valid_field_name(kind) {
            return Err(format!(
                "message type {kind:?}: 1-64 of a-z, 0-9, '_', from a letter"
            ));
        }
        if fields.len() > MAX_FIELDS {
            return Err(format!(
                "{kind}: {} fields (at most {MAX_FIELDS})",
                fields.len()
            ));
        }
        for (i, f) in fields.iter().enumerate() {
            if !valid_field_name(&f.name) {
                return Err(format!(
                    "{kind}: field name {:?}: 1-64 of a-z, 0-9, '_', from a letter",
                    f.name
                ));
            }
            if fields[..i].iter().any(|g| g.name == f.name) {
                return Err(format!("{kind}: field {} twice", f.name));
            }
        }
        Ok(())
    }

    /// An empty body of one of lagnet's own kinds (`state`, `wave`, ...),
    /// whose [`Body::fields`] name the kind's fields.
    pub fn prototype(kind: &str) -> Option<Body> {
        let v = Vec::new;
        Some(match kind {
            "state" => Body::State {
                q: v(),
                qd: v(),
                w: v(),
                b: v(),
                f: v(),
                e: 0.0,
                line: v(),
            },
            "wave" => Body::Wave {
                w: v(),
                b: v(),
                q_hat: v(),
                e: 0.0,
            },
            "torque" => Body::Torque { tau: v() },
            "reference" => Body::Reference { q_d: v() },
            "mrrc_monitor" => Body::MrrcMonitor {
                q_m: v(),
                qd_m: v(),
                q_md: v(),
                q_d: v(),
                v: v(),
                v_m: v(),
                energy: v(),
                line: v(),
            },
            "formation_monitor" => Body::FormationMonitor {
                q_m: v(),
                qd_m: v(),
                q_d: v(),
                q_md: v(),
                tau_m: v(),
                line: v(),
            },
            "formation_errors" => Body::FormationErrors {
                position: v(),
                heading: v(),
                desired_x: v(),
                desired_y: v(),
            },
            "channel_energy" => Body::ChannelEnergy { stored: v() },
            "teleop_wave" => Body::TeleopWave {
                wave: v(),
                b: v(),
                force: v(),
                e: 0.0,
            },
            "teleop_monitor" => Body::TeleopMonitor {
                q: v(),
                qd: v(),
                f: v(),
                tau: v(),
                b: v(),
                f_remote: v(),
                line: v(),
            },
            "avoidance_monitor" => Body::AvoidanceMonitor {
                u: v(),
                u_o: v(),
                u_a: v(),
                own: v(),
                sensed: v(),
                radii: v(),
                goal_error: v(),
            },
            "distances" => Body::Distances { d: v(), r: v() },
            "coordination" => Body::Coordination {
                q: v(),
                qd: v(),
                gamma: v(),
            },
            "smms_master" => Body::SmmsMaster {
                q_m: v(),
                qd_m: v(),
                q_v: v(),
                qd_v: v(),
                f_h: v(),
                f_c: v(),
                reference: v(),
                gamma: v(),
            },
            "smms_slave" => Body::SmmsSlave {
                tau: v(),
                u_a: v(),
                own: v(),
                qd: v(),
                q_v: v(),
                gamma: v(),
                radii: v(),
            },
            "smms_errors" => Body::SmmsErrors {
                e_cf: v(),
                centre: v(),
                e_gamma: v(),
                d_agents: v(),
                d_obstacles: v(),
            },
            "node_status" => Body::NodeStatus { values: v() },
            _ => return None,
        })
    }

    /// Check every numeric field is finite.
    pub fn check_finite(&self) -> Result<(), DecodeError> {
        for (name, v) in self.fields() {
            if v.iter().any(|x| !x.is_finite()) {
                return Err(DecodeError::NonFinite {
                    field: name.to_string(),
                });
            }
        }
        Ok(())
    }
}

/// bincode configuration. The limit bounds what a decoder may allocate, so
/// a garbage length prefix cannot make a node allocate gigabytes.
/// CSV column names of a body of `kind` with (field, length) pairs: vectors
/// flatten to `name[i]`; the scalar impedance of a state or wave is `b`,
/// and the energy counter of a state or wave is `e`.
/// Shared by the node recorders and the export of a recording, so both
/// write the same columns.
pub fn column_names(kind: &str, fields: &[(&str, usize)]) -> Vec<String> {
    let scalar_b = matches!(kind, "state" | "wave");
    let scalar_e = matches!(kind, "state" | "wave" | "teleop_wave");
    let mut out = Vec::new();
    for (name, n) in fields {
        if *n == 1 && ((*name == "b" && scalar_b) || (*name == "e" && scalar_e)) {
            out.push(name.to_string());
        } else {
            out.extend((0..*n).map(|i| format!("{name}[{i}]")));
        }
    }
    out
}

/// The tag of run `run` in its messages ([`Envelope::run`]): 32 bits of
/// FNV-1a of the run id, never 0 (the tag of no run). Two runs alive at
/// once share a tag with probability 2^-32; their keys differ anyway (the
/// run id is in every key), so the tag is a second fence, not the first.
pub fn run_tag(run: &str) -> u32 {
    let mut h: u32 = 0x811c_9dc5;
    for b in run.bytes() {
        h ^= b as u32;
        h = h.wrapping_mul(0x0100_0193);
    }
    h.max(1)
}

fn cfg() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_MESSAGE_BYTES>()
}

/// Every body of lagnet's own, by the name [`Body::kind`] gives it (not
/// the open [`Body::Fields`]).
pub const BODY_KINDS: [&str; 17] = [
    "state",
    "wave",
    "torque",
    "reference",
    "mrrc_monitor",
    "formation_monitor",
    "formation_errors",
    "channel_energy",
    "teleop_wave",
    "teleop_monitor",
    "avoidance_monitor",
    "distances",
    "coordination",
    "smms_master",
    "smms_slave",
    "smms_errors",
    "node_status",
];

/// How one body travels, for a program that encodes and decodes
/// envelopes itself (`docs/protocol.md`, "Envelope bytes"): the tag of its
/// variant in the encoding, and its fields in order, each one number
/// (`scalar`) or a list of numbers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WireBody {
    pub kind: String,
    pub variant: u32,
    pub fields: Vec<WireField>,
}

/// One field of a [`WireBody`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WireField {
    pub name: String,
    pub scalar: bool,
}

/// The variant tag `body` is encoded with (bincode's enum tag, a varint).
pub fn variant_tag(body: &Body) -> u32 {
    let bytes = bincode::serde::encode_to_vec(body, cfg()).expect("a body encodes");
    let (tag, _): (u32, usize) =
        bincode::decode_from_slice(&bytes, bincode::config::standard()).expect("a varint first");
    tag
}

/// The wire form of every body of [`BODY_KINDS`], and the variant tag of
/// the open message [`Body::Fields`] (its fields travel by name).
pub fn wire_bodies() -> (Vec<WireBody>, u32) {
    let bodies = BODY_KINDS
        .iter()
        .map(|kind| {
            let proto = Body::prototype(kind).expect("every listed kind has a prototype");
            WireBody {
                kind: kind.to_string(),
                variant: variant_tag(&proto),
                // a prototype's lists are empty, its numbers one each
                fields: proto
                    .fields()
                    .iter()
                    .map(|(n, v)| WireField {
                        name: n.to_string(),
                        scalar: v.len() == 1,
                    })
                    .collect(),
            }
        })
        .collect();
    let open = Body::Fields {
        kind: "x".into(),
        fields: Vec::new(),
    };
    (bodies, variant_tag(&open))
}

/// A body's numbers in one block of memory, for messages that wait: a
/// channel holds each message in flight this way. One allocation, read in
/// one sweep when the message is delivered, instead of one per field
/// scattered over the heap (at 1024 agents with the dissertation's delays
/// some 200 000 messages are in flight, and every field of every message
/// missed the cache at its delivery). The open [`Body::Fields`] has no
/// flat form: its names travel with it.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatBody {
    /// Index into [`BODY_KINDS`].
    kind: u8,
    /// See [`flatten_into`].
    data: Box<[f64]>,
}

impl FlatBody {
    /// The flat form of `body` (`None` for a [`Body::Fields`]).
    pub fn of(body: &Body) -> Option<FlatBody> {
        let mut data = Vec::new();
        let kind = flatten_into(body, &mut data)?;
        Some(FlatBody {
            kind,
            data: data.into_boxed_slice(),
        })
    }

    /// The body again, equal to the one it was made of.
    pub fn body(&self) -> Body {
        unflatten(self.kind, &self.data)
    }

    /// Its flat form ([`flatten_into`]'s lengths, then values).
    pub fn values(&self) -> &[f64] {
        &self.data
    }
}

/// Append `body`'s flat form to `out`: its fields' lengths, then their
/// values, in the order of [`Body::fields`]. Returns its kind (an index
/// into [`BODY_KINDS`]), for [`unflatten`]; `None` (nothing appended) for
/// a [`Body::Fields`].
pub fn flatten_into(body: &Body, out: &mut Vec<f64>) -> Option<u8> {
    let kind = body.kind_index()? as u8;
    let fields = body.fields();
    let values: usize = fields.iter().map(|(_, v)| v.len()).sum();
    out.reserve(fields.len() + values);
    // lengths are small integers: exact as f64
    out.extend(fields.iter().map(|(_, v)| v.len() as f64));
    for (_, v) in fields.iter() {
        out.extend_from_slice(v);
    }
    Some(kind)
}

/// The body whose flat form ([`flatten_into`]) of kind `kind` starts at
/// `data[0]` (what follows it in `data` is not read).
pub fn unflatten(kind: u8, data: &[f64]) -> Body {
    let mut body = Body::prototype(BODY_KINDS[usize::from(kind)])
        .expect("a flat body's kind is one of BODY_KINDS");
    let slots = body.slots_mut();
    let (lens, mut values) = data.split_at(slots.len);
    for (slot, len) in slots.items.into_iter().zip(lens) {
        let (mine, rest) = values.split_at(*len as usize);
        values = rest;
        match slot {
            Slot::Vec(x) => *x = mine.to_vec(),
            Slot::Scalar(x) => *x = mine[0],
            Slot::None => {}
        }
    }
    body
}

/// An envelope without its body: what a message is besides its numbers
/// (see [`Envelope::split`]). `S` is how the sender is named: its name,
/// or a number that stands for it where names are kept apart
/// ([`crate::sim::run_piped`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Head<S = std::sync::Arc<str>> {
    pub magic: [u8; 4],
    pub version: u16,
    pub run: u32,
    pub seq: u64,
    pub sender: S,
    pub stamp: f64,
    pub due: f64,
    pub hops: u8,
}

impl<S> Head<S> {
    /// The same head with its sender named by `f` of it.
    pub fn naming<T>(self, f: impl FnOnce(S) -> T) -> Head<T> {
        Head {
            magic: self.magic,
            version: self.version,
            run: self.run,
            seq: self.seq,
            sender: f(self.sender),
            stamp: self.stamp,
            due: self.due,
            hops: self.hops,
        }
    }
}

impl Head {
    /// The envelope of this head with `body`.
    pub fn with(self, body: Body) -> Envelope {
        Envelope {
            magic: self.magic,
            version: self.version,
            run: self.run,
            seq: self.seq,
            sender: self.sender,
            stamp: self.stamp,
            due: self.due,
            hops: self.hops,
            body,
        }
    }
}

impl Envelope {
    /// The head and the body ([`Head::with`] puts them together again).
    pub fn split(self) -> (Head, Body) {
        let Envelope {
            magic,
            version,
            run,
            seq,
            sender,
            stamp,
            due,
            hops,
            body,
        } = self;
        (
            Head {
                magic,
                version,
                run,
                seq,
                sender,
                stamp,
                due,
                hops,
            },
            body,
        )
    }

    pub fn new(seq: u64, sender: &str, stamp: f64, body: Body) -> Self {
        Self::from(seq, sender.into(), stamp, body)
    }

    /// [`Envelope::new`] with the sender's name already shared.
    pub fn from(seq: u64, sender: std::sync::Arc<str>, stamp: f64, body: Body) -> Self {
        Self {
            magic: MAGIC,
            version: SCHEMA_VERSION,
            run: 0,
            seq,
            sender,
            stamp,
            due: stamp,
            hops: 0,
            body,
        }
    }

    /// Encode into `buf` (cleared first). States and waves, the bodies a
    /// loop sends at its rate, are written by hand (`msg::fast`: the same
    /// bytes, a fifth of the time); every other body through serde.
    pub fn encode_into(&self, buf: &mut Vec<u8>) {
        if !fast::encode(self, buf) {
            self.encode_serde_into(buf);
        }
    }

    /// [`Envelope::encode`] through serde and bincode alone (tests write
    /// what the hand path would refuse, a NaN for one).
    #[cfg(test)]
    fn encode_serde_bytes(&self) -> Vec<u8> {
        let mut v = Vec::new();
        self.encode_serde_into(&mut v);
        v
    }

    /// [`Envelope::encode_into`] through serde and bincode alone.
    fn encode_serde_into(&self, buf: &mut Vec<u8>) {
        buf.clear();
        // Encoding a value of this shape cannot fail; a failure would be a bug.
        bincode::serde::encode_into_std_write(self, buf, cfg()).expect("envelope encodes");
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut v = Vec::with_capacity(128);
        self.encode_into(&mut v);
        v
    }

    /// Decode and validate: version first, then shape, then finiteness.
    /// Never panics, whatever the bytes. A valid state or wave is read by
    /// hand (`msg::fast`); everything else, and every invalid message,
    /// through serde, which says what is wrong.
    pub fn decode(bytes: &[u8]) -> Result<Envelope, DecodeError> {
        let mut env = Envelope::new(0, "", 0.0, Body::Torque { tau: Vec::new() });
        if fast::decode_into(bytes, &mut env) {
            return Ok(env);
        }
        Self::decode_serde(bytes)
    }

    /// [`Envelope::decode`] into `last`, the envelope the previous message
    /// on the same input was decoded into: a state or wave like it reuses
    /// its sender's name and its vectors, so a loop's input decodes without
    /// allocating. `last` holds the result (and nothing after an error).
    pub fn decode_reusing<'a>(
        bytes: &[u8],
        last: &'a mut Option<Envelope>,
    ) -> Result<&'a Envelope, DecodeError> {
        let reused = last
            .as_mut()
            .is_some_and(|env| fast::decode_into(bytes, env));
        if !reused {
            *last = None;
            *last = Some(Self::decode(bytes)?);
        }
        Ok(last.as_ref().expect("decoded above"))
    }

    /// [`Envelope::decode`] through serde and bincode alone.
    fn decode_serde(bytes: &[u8]) -> Result<Envelope, DecodeError> {
        if bytes.len() > MAX_MESSAGE_BYTES {
            return Err(DecodeError::TooLarge(bytes.len()));
        }
        if bytes.len() < 5 || bytes[..4] != MAGIC {
            return Err(DecodeError::Malformed(
                "not a lagnet envelope (bad magic)".into(),
            ));
        }
        let (version, _): (u16, usize) = bincode::serde::decode_from_slice(&bytes[4..], cfg())
            .map_err(|e| DecodeError::Malformed(e.to_string()))?;
        if version != SCHEMA_VERSION {
            return Err(DecodeError::Version {
                got: version,
                want: SCHEMA_VERSION,
            });
        }
        let (env, used): (Envelope, usize) = bincode::serde::decode_from_slice(bytes, cfg())
            .map_err(|e| DecodeError::Malformed(e.to_string()))?;
        if used != bytes.len() {
            return Err(DecodeError::Malformed(format!(
                "{} trailing bytes",
                bytes.len() - used
            )));
        }
        if !env.stamp.is_finite() {
            return Err(DecodeError::NonFinite {
                field: "stamp".into(),
            });
        }
        if !env.due.is_finite() {
            return Err(DecodeError::NonFinite {
                field: "due".into(),
            });
        }
        env.body.check_finite()?;
        env.body.check_shape().map_err(DecodeError::Malformed)?;
        Ok(env)
    }
}

/// The fields of an envelope before its body, read without decoding the
/// body or allocating ([`Envelope::peek`]): what a node that forwards the
/// bytes (a channel) needs to schedule them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Header<'a> {
    pub run: u32,
    pub seq: u64,
    pub sender: &'a str,
    pub stamp: f64,
    pub due: f64,
    pub hops: u8,
    /// Where the body starts in the bytes: `due` is the 8 bytes before
    /// `hops`, the byte before it ([`Envelope::patch`]).
    pub body_at: usize,
}

/// The envelope's fields up to `hops`, in wire order (bincode writes a
/// struct as its fields in order, so decoding this prefix of an
/// [`Envelope`] reads exactly its header and says where the body starts).
#[derive(Deserialize)]
struct HeaderWire<'a> {
    magic: [u8; 4],
    version: u16,
    run: u32,
    seq: u64,
    #[serde(borrow)]
    sender: &'a str,
    stamp: f64,
    due: f64,
    hops: u8,
}

impl Envelope {
    /// Rewrite `due` and `hops` in place in `bytes`, an encoding whose
    /// header [`Envelope::peek`] read with body at `body_at`: both are
    /// fixed-width on the wire (an f64 and a u8 end the header), so
    /// nothing moves.
    pub fn patch(bytes: &mut [u8], body_at: usize, due: f64, hops: u8) {
        let h = body_at - 1;
        bytes[h - 8..h].copy_from_slice(&due.to_le_bytes());
        bytes[h] = hops;
    }

    /// Read and validate the header of an encoded envelope (size, magic,
    /// version, a UTF-8 sender, finite stamp and due) without touching the
    /// body. Never panics. A forwarder that does not look at bodies
    /// leaves their validation to the node that decodes them.
    pub fn peek(bytes: &[u8]) -> Result<Header<'_>, DecodeError> {
        if bytes.len() > MAX_MESSAGE_BYTES {
            return Err(DecodeError::TooLarge(bytes.len()));
        }
        let (w, used): (HeaderWire, usize) = bincode::serde::borrow_decode_from_slice(bytes, cfg())
            .map_err(|e| DecodeError::Malformed(e.to_string()))?;
        if w.magic != MAGIC {
            return Err(DecodeError::Malformed(
                "not a lagnet envelope (bad magic)".into(),
            ));
        }
        if w.version != SCHEMA_VERSION {
            return Err(DecodeError::Version {
                got: w.version,
                want: SCHEMA_VERSION,
            });
        }
        if !w.stamp.is_finite() {
            return Err(DecodeError::NonFinite {
                field: "stamp".into(),
            });
        }
        if !w.due.is_finite() {
            return Err(DecodeError::NonFinite {
                field: "due".into(),
            });
        }
        if used >= bytes.len() {
            return Err(DecodeError::Malformed("no body".into()));
        }
        Ok(Header {
            run: w.run,
            seq: w.seq,
            sender: w.sender,
            stamp: w.stamp,
            due: w.due,
            hops: w.hops,
            body_at: used,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_of_a_kind_outside_lagnet_describes_itself_and_survives_the_wire() {
        let body = Body::fields_message(
            "pd_monitor",
            vec![("q".into(), vec![1.0, 2.0]), ("energy".into(), vec![0.5])],
        )
        .unwrap();
        assert_eq!(body.kind(), "pd_monitor");
        assert_eq!(body.columns(), ["q[0]", "q[1]", "energy[0]"]);
        let names: Vec<&str> = body.fields().iter().map(|(n, _)| *n).collect();
        assert_eq!(names, ["q", "energy"]);
        let env = Envelope::new(3, "pd", 0.25, body.clone());
        let back = Envelope::decode(&env.encode()).unwrap();
        assert_eq!(back.body, body);
        // what the decoder refuses, whoever encoded it
        for (kind, fields, why) in [
            ("PD", vec![("q", 1)], "message type"),
            ("pd", vec![("Q", 1)], "field name"),
            ("pd", vec![("q", 1), ("q", 2)], "twice"),
        ] {
            let bad = Body::Fields {
                kind: kind.into(),
                fields: fields
                    .iter()
                    .map(|(n, k)| Field {
                        name: n.to_string(),
                        values: vec![0.0; *k],
                    })
                    .collect(),
            };
            let e = Envelope::decode(&Envelope::new(0, "x", 0.0, bad).encode()).unwrap_err();
            assert!(e.to_string().contains(why), "{e}");
        }
        let many: Vec<(String, Vec<f64>)> = (0..=MAX_FIELDS)
            .map(|i| (format!("f{i}"), vec![0.0]))
            .collect();
        assert!(Body::fields_message("pd", many).is_err());
        let nan = Body::fields_message("pd", vec![("q".into(), vec![f64::NAN])]).unwrap();
        let e = Envelope::decode(&Envelope::new(0, "x", 0.0, nan).encode()).unwrap_err();
        assert_eq!(e, DecodeError::NonFinite { field: "q".into() });
    }

    #[test]
    fn the_places_of_a_bodys_fields_are_its_fields_in_order() {
        for (i, kind) in BODY_KINDS.iter().enumerate() {
            let mut b = Body::prototype(kind).unwrap();
            assert_eq!(b.kind_index(), Some(i), "{kind}");
            assert_eq!(b.kind(), *kind);
            // field k gets k + 1 (a vector: k + 1 values of it)
            let slots = b.slots_mut();
            let n = slots.len;
            for (k, slot) in slots.items.into_iter().enumerate() {
                let x = (k + 1) as f64;
                match slot {
                    Slot::Vec(v) => *v = vec![x; k + 1],
                    Slot::Scalar(s) => *s = x,
                    Slot::None => assert!(k >= n, "{kind}: field {k} has no place"),
                }
            }
            let fields = b.fields();
            assert_eq!(fields.len(), n, "{kind}");
            for (k, (name, v)) in fields.iter().enumerate() {
                let x = (k + 1) as f64;
                assert!(v.iter().all(|y| *y == x), "{kind}.{name}: {v:?}");
                assert!(v.len() == 1 || v.len() == k + 1, "{kind}.{name}");
            }
        }
        let open = Body::fields_message("x", vec![("a".into(), vec![1.0])]).unwrap();
        assert_eq!(open.kind_index(), None);
        assert!(FlatBody::of(&open).is_none());
    }

    #[test]
    fn a_flat_body_gives_back_the_body_it_was_made_of() {
        for kind in BODY_KINDS {
            let mut b = Body::prototype(kind).unwrap();
            // every field different, one left empty, values no decimal
            // round trip would keep
            for (k, slot) in b.slots_mut().items.into_iter().enumerate() {
                match slot {
                    Slot::Vec(v) if k == 1 => v.clear(),
                    Slot::Vec(v) => {
                        *v = (0..k + 2)
                            .map(|j| (j as f64 + 0.1) / 3.0 - k as f64)
                            .collect()
                    }
                    Slot::Scalar(s) => *s = -1.0 / 7.0 - k as f64,
                    Slot::None => {}
                }
            }
            let flat = FlatBody::of(&b).unwrap();
            assert_eq!(flat.body(), b, "{kind}");
            // in an arena, after something else
            let mut arena = vec![9.0; 3];
            let k = flatten_into(&b, &mut arena).unwrap();
            assert_eq!(unflatten(k, &arena[3..]), b, "{kind}");
            assert_eq!(flat.body().columns(), b.columns(), "{kind}");
        }
    }

    #[test]
    fn every_body_is_made_from_its_named_fields_and_gives_them_back() {
        let kinds = BODY_KINDS;
        for kind in kinds {
            let proto = Body::prototype(kind).unwrap();
            assert_eq!(proto.kind(), kind);
            let named: Vec<(String, Vec<f64>)> = proto
                .fields()
                .iter()
                .enumerate()
                .map(|(i, (n, v))| {
                    let len = if v.len() == 1 { 1 } else { i + 2 };
                    (
                        n.to_string(),
                        (0..len).map(|k| (10 * i + k) as f64).collect(),
                    )
                })
                .collect();
            let b = Body::from_named(kind, named.clone()).unwrap();
            let back: Vec<(String, Vec<f64>)> = b
                .fields()
                .iter()
                .map(|(n, v)| (n.to_string(), v.to_vec()))
                .collect();
            assert_eq!(back, named, "{kind}");
            // a missing field, an unknown one, a scalar given two values
            let e = Body::from_named(kind, named[1..].to_vec()).unwrap_err();
            assert!(e.contains("needs field"), "{kind}: {e}");
            let mut extra = named.clone();
            extra.push(("zz".into(), vec![]));
            assert!(Body::from_named(kind, extra)
                .unwrap_err()
                .contains("no field zz"));
        }
        let mut s = Body::prototype("state")
            .unwrap()
            .fields()
            .iter()
            .map(|(n, v)| (n.to_string(), v.to_vec()))
            .collect::<Vec<_>>();
        s.iter_mut().find(|(n, _)| n == "e").unwrap().1 = vec![1.0, 2.0];
        assert!(Body::from_named("state", s).unwrap_err().contains("scalar"));
        // any other type name is a message of its own
        let b = Body::from_named("pd_monitor", vec![("u".into(), vec![1.0])]).unwrap();
        assert!(matches!(b, Body::Fields { .. }));
    }

    #[test]
    fn a_declared_message_says_which_columns_it_has() {
        let d = MessageDecl {
            kind: "pd_monitor".into(),
            fields: vec![
                FieldDecl::vector("q", Some(2)),
                FieldDecl::vector("e", None),
            ],
        };
        for ok in ["t", "stamp", "q[0]", "q[1]", "e[7]"] {
            assert!(d.check_column(ok).is_ok(), "{ok}");
        }
        for (bad, why) in [
            ("q[2]", "has 2 entries"),
            ("q", "is a vector"),
            ("x[0]", "has no field \"x\""),
            ("q[a]", "not a column"),
        ] {
            let e = d.check_column(bad).unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
        }
        // lagnet's own bodies: every field by name; `b` and `e` of a state
        // are scalars, `b` one per coordinate in Chapter 4
        let s = MessageDecl::of_body("state").unwrap();
        for ok in ["q[0]", "b", "b[2]", "e", "line[3]"] {
            assert!(s.check_column(ok).is_ok(), "{ok}");
        }
        assert!(s.check_column("tau[0]").is_err());
        // every body kind has a prototype with the same fields
        let status = Body::NodeStatus { values: vec![] };
        assert_eq!(MessageDecl::of_body(status.kind()).unwrap().fields.len(), 1);
        assert!(MessageDecl::of_body("no_such_body").is_none());
    }

    #[test]
    fn run_tags_tell_runs_apart_and_survive_the_wire() {
        let (a, b) = (run_tag("r8c1f0a2b3c4d"), run_tag("r8c1f0a2b3c4e"));
        assert_ne!(a, b);
        assert_ne!(a, 0);
        assert_eq!(a, run_tag("r8c1f0a2b3c4d"), "a tag is a function of the id");
        let mut e = sample();
        assert_eq!(e.run, 0, "a message made outside a run carries no tag");
        e.run = a;
        assert_eq!(Envelope::decode(&e.encode()).unwrap().run, a);
    }

    fn sample() -> Envelope {
        Envelope::new(
            7,
            "plant",
            1.25,
            Body::State {
                q: vec![1.0, 2.0],
                qd: vec![0.1, -0.2],
                w: vec![0.0, 0.5],
                b: vec![0.3],
                f: vec![0.0, 0.0],
                e: 0.0,
                line: vec![],
            },
        )
    }

    #[test]
    fn peek_reads_the_header_and_patch_rewrites_due_and_hops() {
        // names and numbers of every width the varints take
        for (seq, sender, run) in [
            (0u64, "p", 0u32),
            (250, "plant", 7),
            (251, "a-much-longer-node-name-than-usual", 70_000),
            (u64::MAX, "vehicle1024", u32::MAX),
        ] {
            let mut e = sample();
            e.seq = seq;
            e.sender = sender.into();
            e.run = run;
            e.due = 3.5;
            e.hops = 2;
            let mut bytes = e.encode();
            let h = Envelope::peek(&bytes).unwrap();
            assert_eq!(
                (h.run, h.seq, h.sender, h.stamp, h.due, h.hops),
                (run, seq, sender, 1.25, 3.5, 2)
            );
            let at = h.body_at;
            Envelope::patch(&mut bytes, at, 9.75, 3);
            let mut want = e.clone();
            want.due = 9.75;
            want.hops = 3;
            assert_eq!(Envelope::decode(&bytes).unwrap(), want, "seq {seq}");
            assert_eq!(bytes, want.encode(), "patched bytes are the encoding");
        }
    }

    #[test]
    fn peek_refuses_what_decode_refuses_in_the_header() {
        let e = sample();
        let good = e.encode();
        let mut bad = good.clone();
        bad[0] = b'X';
        assert!(matches!(
            Envelope::peek(&bad),
            Err(DecodeError::Malformed(_))
        ));
        let mut v = e.clone();
        v.version += 1;
        assert!(matches!(
            Envelope::peek(&v.encode()),
            Err(DecodeError::Version { .. })
        ));
        let mut n = e.clone();
        n.due = f64::INFINITY;
        assert_eq!(
            Envelope::peek(&n.encode()),
            Err(DecodeError::NonFinite {
                field: "due".into()
            })
        );
        n.due = 0.0;
        n.stamp = f64::NAN;
        assert_eq!(
            Envelope::peek(&n.encode()),
            Err(DecodeError::NonFinite {
                field: "stamp".into()
            })
        );
        for cut in 0..e.encode().len() {
            // a truncated header is refused; a truncated body is for the decoder
            let r = Envelope::peek(&good[..cut]);
            if let Ok(h) = r {
                assert!(h.body_at < cut);
            }
        }
        assert!(Envelope::peek(&vec![0u8; MAX_MESSAGE_BYTES + 1]).is_err());
    }

    #[test]
    fn roundtrip() {
        let e = sample();
        assert_eq!(Envelope::decode(&e.encode()).unwrap(), e);
    }

    #[test]
    fn refuses_other_version() {
        let mut e = sample();
        e.version = SCHEMA_VERSION + 1;
        assert_eq!(
            Envelope::decode(&e.encode()),
            Err(DecodeError::Version {
                got: SCHEMA_VERSION + 1,
                want: SCHEMA_VERSION
            })
        );
    }

    #[test]
    fn refuses_nan() {
        let mut e = sample();
        if let Body::State { qd, .. } = &mut e.body {
            qd[1] = f64::NAN;
        }
        assert_eq!(
            Envelope::decode(&e.encode()),
            Err(DecodeError::NonFinite { field: "qd".into() })
        );
        let mut e = sample();
        e.stamp = f64::INFINITY;
        assert_eq!(
            Envelope::decode(&e.encode()),
            Err(DecodeError::NonFinite {
                field: "stamp".into()
            })
        );
    }

    #[test]
    fn garbage_never_panics() {
        let good = sample().encode();
        let mut s = 99u64;
        for len in 0..good.len() {
            let _ = Envelope::decode(&good[..len]);
        }
        for _ in 0..5000 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let mut b = good.clone();
            let i = (s >> 33) as usize % b.len();
            b[i] ^= (s >> 13) as u8 | 1;
            let _ = Envelope::decode(&b);
        }
        assert!(matches!(
            Envelope::decode(&[0xff; 64]),
            Err(DecodeError::Malformed(_))
        ));
        assert!(matches!(
            Envelope::decode(&[0x01, 0x00, 0x00]),
            Err(DecodeError::Malformed(_))
        ));
        assert!(Envelope::decode(&vec![1u8; MAX_MESSAGE_BYTES + 1]).is_err());
    }

    #[test]
    fn columns_flatten_vectors() {
        assert_eq!(
            sample().body.columns(),
            vec!["q[0]", "q[1]", "qd[0]", "qd[1]", "w[0]", "w[1]", "b", "f[0]", "f[1]", "e"]
        );
        // the line's figures of a wave-fed plant flatten like any vector
        let mut s = sample().body;
        if let Body::State { line, .. } = &mut s {
            *line = vec![0.0; 4];
        }
        assert_eq!(
            s.columns()[9..],
            ["e", "line[0]", "line[1]", "line[2]", "line[3]"]
        );
    }
}
