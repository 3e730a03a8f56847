//! A configuration tree that remembers where every value came from (file,
//! line, column, or a `--set` override), and a reader over it that names the
//! file, line and field in every error and refuses unknown fields.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::sync::Arc;
use toml::de::{DeTable, DeValue};
use toml::Spanned;

/// The largest magnitude of any number in a graph file. Far beyond every
/// physical quantity lagnet models, and far enough below f64's range that
/// squares and products of such numbers stay finite (a state of 1e308
/// overflows the first step of an integrator).
pub const MAX_MAGNITUDE: f64 = 1e12;

/// Where a value was written.
#[derive(Debug, Clone, PartialEq)]
pub enum Origin {
    File {
        path: Arc<str>,
        line: usize,
        col: usize,
    },
    Override(String),
    Default,
    /// A value produced by a template (`graph/expand.rs`): where the
    /// template wrote it, the template's name and the instance's index.
    Expanded {
        at: Box<Origin>,
        template: Arc<str>,
        index: Arc<str>,
    },
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Origin::File { path, line, col } => write!(f, "{path}:{line}:{col}"),
            Origin::Override(arg) => write!(f, "--set {arg}"),
            Origin::Default => write!(f, "(default)"),
            Origin::Expanded {
                at,
                template,
                index,
            } => write!(f, "{at} (template `{template}`, {index})"),
        }
    }
}

/// An error that names where it is and which field it is about.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    pub origin: Origin,
    pub field: String,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}: {}", self.origin, self.message)
        } else {
            write!(
                f,
                "{}: field `{}`: {}",
                self.origin, self.field, self.message
            )
        }
    }
}

impl std::error::Error for ConfigError {}

/// Gives the text of a file a configuration refers to (delay traces), by
/// the path written in it.
pub type FileReader = dyn Fn(&str) -> Result<String, String>;

/// A value of the tree.
#[derive(Debug, Clone, PartialEq)]
pub enum Val {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
    Array(Vec<Item>),
    Table(BTreeMap<String, Item>),
}

/// A value and where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Item {
    pub val: Val,
    pub origin: Origin,
}

impl Val {
    fn type_name(&self) -> &'static str {
        match self {
            Val::Str(_) => "a string",
            Val::Int(_) => "an integer",
            Val::Float(_) => "a float",
            Val::Bool(_) => "a boolean",
            Val::Array(_) => "an array",
            Val::Table(_) => "a table",
        }
    }
}

fn line_col(src: &str, offset: usize) -> (usize, usize) {
    let before = &src[..offset.min(src.len())];
    let line = before.matches('\n').count() + 1;
    let col = before
        .rfind('\n')
        .map(|i| before.len() - i)
        .unwrap_or(before.len() + 1);
    (line, col)
}

fn convert(v: &Spanned<DeValue<'_>>, path: &Arc<str>, src: &str) -> Result<Item, String> {
    let (line, col) = line_col(src, v.span().start);
    let origin = Origin::File {
        path: path.clone(),
        line,
        col,
    };
    let val = match v.get_ref() {
        DeValue::String(s) => Val::Str(s.to_string()),
        DeValue::Integer(i) => {
            let s = i.as_str().replace('_', "");
            let parsed = match i.radix() {
                10 => s.parse::<i64>().ok(),
                r => i64::from_str_radix(&s, r).ok(),
            };
            Val::Int(
                parsed.ok_or_else(|| format!("{origin}: integer {} out of range", i.as_str()))?,
            )
        }
        DeValue::Float(x) => {
            let s = x.as_str().replace('_', "");
            let f = match s.as_str() {
                "inf" | "+inf" => f64::INFINITY,
                "-inf" => f64::NEG_INFINITY,
                "nan" | "+nan" | "-nan" => f64::NAN,
                _ => s
                    .parse::<f64>()
                    .map_err(|e| format!("{origin}: bad float {s}: {e}"))?,
            };
            Val::Float(f)
        }
        DeValue::Boolean(b) => Val::Bool(*b),
        DeValue::Datetime(d) => Val::Str(d.to_string()),
        DeValue::Array(a) => Val::Array(
            a.iter()
                .map(|e| convert(e, path, src))
                .collect::<Result<_, _>>()?,
        ),
        DeValue::Table(t) => Val::Table(convert_table(t, path, src)?),
    };
    Ok(Item { val, origin })
}

fn convert_table(
    t: &DeTable<'_>,
    path: &Arc<str>,
    src: &str,
) -> Result<BTreeMap<String, Item>, String> {
    let mut out = BTreeMap::new();
    for (k, v) in t.iter() {
        out.insert(k.get_ref().to_string(), convert(v, path, src)?);
    }
    Ok(out)
}

/// Parse a TOML document into a located tree.
pub fn parse_toml(path: &str, src: &str) -> Result<Item, ConfigError> {
    let path: Arc<str> = Arc::from(path);
    let doc = DeTable::parse(src).map_err(|e| {
        let (line, col) = e.span().map(|s| line_col(src, s.start)).unwrap_or((1, 1));
        ConfigError {
            origin: Origin::File {
                path: path.clone(),
                line,
                col,
            },
            field: String::new(),
            message: format!("TOML syntax error: {}", e.message()),
        }
    })?;
    let table = convert_table(doc.get_ref(), &path, src).map_err(|m| ConfigError {
        origin: Origin::File {
            path: path.clone(),
            line: 1,
            col: 1,
        },
        field: String::new(),
        message: m,
    })?;
    Ok(Item {
        val: Val::Table(table),
        origin: Origin::File {
            path,
            line: 1,
            col: 1,
        },
    })
}

/// Apply `a.b.c=value`. The value is read as a TOML value (`0.3`, `true`,
/// `[1, 2]`, `"x"`); anything that does not parse as one is taken as a bare
/// string, so `--set plant.model=helicopter4` works without quotes.
pub fn apply_override(root: &mut Item, arg: &str) -> Result<(), ConfigError> {
    apply_override_as(root, arg, arg)
}

/// [`apply_override`] of `resolved`, reported as the user's `arg`.
pub fn apply_override_as(
    root: &mut Item,
    resolved: &str,
    user_arg: &str,
) -> Result<(), ConfigError> {
    let arg = resolved;
    let err = |m: String| ConfigError {
        origin: Origin::Override(user_arg.to_string()),
        field: String::new(),
        message: m,
    };
    let (path, raw) = arg
        .split_once('=')
        .ok_or_else(|| err("expected key.path=value".into()))?;
    let keys: Vec<&str> = path.trim().split('.').collect();
    if keys.iter().any(|k| k.is_empty()) {
        return Err(err(format!("bad key path `{path}`")));
    }
    let origin = Origin::Override(user_arg.to_string());
    let val = match DeValue::parse(raw.trim()) {
        Ok(v) => {
            let mut item = convert(&v, &Arc::from("--set"), raw.trim()).map_err(err)?;
            retag(&mut item, &origin);
            item.val
        }
        Err(_) => Val::Str(raw.trim().to_string()),
    };
    let mut cur = root;
    for (i, k) in keys.iter().enumerate() {
        // a numeric segment indexes an array: `net.routes.0.delay=0.3`
        if let (true, Ok(idx)) = (matches!(cur.val, Val::Array(_)), k.parse::<usize>()) {
            let Val::Array(a) = &mut cur.val else {
                unreachable!("checked above")
            };
            let len = a.len();
            if idx >= len {
                return Err(err(format!(
                    "`{}` has {len} entries, no index {idx}",
                    keys[..i].join(".")
                )));
            }
            if i + 1 == keys.len() {
                a[idx] = Item { val, origin };
                return Ok(());
            }
            cur = &mut a[idx];
            continue;
        }
        let Val::Table(t) = &mut cur.val else {
            return Err(err(format!("`{}` is not a table", keys[..i].join("."))));
        };
        if i + 1 == keys.len() {
            t.insert(k.to_string(), Item { val, origin });
            return Ok(());
        }
        cur = t.entry(k.to_string()).or_insert_with(|| Item {
            val: Val::Table(BTreeMap::new()),
            origin: origin.clone(),
        });
    }
    unreachable!("keys is never empty")
}

fn retag(item: &mut Item, origin: &Origin) {
    item.origin = origin.clone();
    match &mut item.val {
        Val::Array(a) => a.iter_mut().for_each(|e| retag(e, origin)),
        Val::Table(t) => t.values_mut().for_each(|e| retag(e, origin)),
        _ => {}
    }
}

/// Typed, located access to one table of the tree. Every key read is
/// marked; [`Reader::finish`] refuses the keys nobody read.
pub struct Reader<'a> {
    path: String,
    origin: &'a Origin,
    table: &'a BTreeMap<String, Item>,
    used: RefCell<BTreeSet<String>>,
}

impl<'a> Reader<'a> {
    pub fn new(path: &str, item: &'a Item) -> Result<Self, ConfigError> {
        match &item.val {
            Val::Table(t) => Ok(Self {
                path: path.to_string(),
                origin: &item.origin,
                table: t,
                used: RefCell::default(),
            }),
            other => Err(ConfigError {
                origin: item.origin.clone(),
                field: path.to_string(),
                message: format!("expected a table, found {}", other.type_name()),
            }),
        }
    }

    /// Dotted path of a key of this table.
    pub fn field(&self, key: &str) -> String {
        if self.path.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.path)
        }
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    /// An error about `key` located at its value (or at the table if absent).
    pub fn error(&self, key: &str, message: impl Into<String>) -> ConfigError {
        let origin = self
            .table
            .get(key)
            .map(|i| i.origin.clone())
            .unwrap_or_else(|| self.origin.clone());
        ConfigError {
            origin,
            field: self.field(key),
            message: message.into(),
        }
    }

    /// Is `key` present and a table?
    pub fn is_table(&self, key: &str) -> bool {
        matches!(self.table.get(key).map(|i| &i.val), Some(Val::Table(_)))
    }

    /// Is `key` present and a string?
    pub fn is_str(&self, key: &str) -> bool {
        matches!(self.table.get(key).map(|i| &i.val), Some(Val::Str(_)))
    }

    /// Is `key` present and an array?
    pub fn is_array(&self, key: &str) -> bool {
        matches!(self.table.get(key).map(|i| &i.val), Some(Val::Array(_)))
    }

    /// Strings of an array (`["q", "qd"]`).
    pub fn opt_strings(&self, key: &str) -> Result<Option<Vec<String>>, ConfigError> {
        match self.get(key) {
            None => Ok(None),
            Some(item) => match &item.val {
                Val::Array(a) => a
                    .iter()
                    .map(|e| match &e.val {
                        Val::Str(s) => Ok(s.clone()),
                        _ => Err(self.wrong(key, e, "a string")),
                    })
                    .collect::<Result<Vec<_>, _>>()
                    .map(Some),
                _ => Err(self.wrong(key, item, "an array of strings")),
            },
        }
    }

    pub fn has(&self, key: &str) -> bool {
        self.table.contains_key(key)
    }

    pub fn keys(&self) -> Vec<String> {
        self.table.keys().cloned().collect()
    }

    fn get(&self, key: &str) -> Option<&'a Item> {
        self.used.borrow_mut().insert(key.to_string());
        self.table.get(key)
    }

    fn missing(&self, key: &str, what: &str) -> ConfigError {
        ConfigError {
            origin: self.origin.clone(),
            field: self.field(key),
            message: format!("missing (expected {what})"),
        }
    }

    fn wrong(&self, key: &str, item: &Item, what: &str) -> ConfigError {
        ConfigError {
            origin: item.origin.clone(),
            field: self.field(key),
            message: format!("expected {what}, found {}", item.val.type_name()),
        }
    }

    fn num(&self, key: &str, item: &Item) -> Result<f64, ConfigError> {
        let x = match item.val {
            Val::Float(x) => x,
            Val::Int(i) => i as f64,
            _ => return Err(self.wrong(key, item, "a number")),
        };
        if !x.is_finite() {
            return Err(ConfigError {
                origin: item.origin.clone(),
                field: self.field(key),
                message: format!("{x} is not a finite number"),
            });
        }
        if x.abs() > MAX_MAGNITUDE {
            return Err(ConfigError {
                origin: item.origin.clone(),
                field: self.field(key),
                message: format!(
                    "{x:e} is out of range: a graph's numbers are at most {MAX_MAGNITUDE:e} in magnitude"
                ),
            });
        }
        Ok(x)
    }

    pub fn opt_f64(&self, key: &str) -> Result<Option<f64>, ConfigError> {
        self.get(key).map(|i| self.num(key, i)).transpose()
    }

    pub fn f64(&self, key: &str) -> Result<f64, ConfigError> {
        self.opt_f64(key)?
            .ok_or_else(|| self.missing(key, "a number"))
    }

    pub fn f64_or(&self, key: &str, default: f64) -> Result<f64, ConfigError> {
        Ok(self.opt_f64(key)?.unwrap_or(default))
    }

    pub fn opt_u64(&self, key: &str) -> Result<Option<u64>, ConfigError> {
        match self.get(key) {
            None => Ok(None),
            Some(i) => match i.val {
                Val::Int(v) if v >= 0 => Ok(Some(v as u64)),
                _ => Err(self.wrong(key, i, "a non-negative integer")),
            },
        }
    }

    pub fn opt_vec_f64(&self, key: &str) -> Result<Option<Vec<f64>>, ConfigError> {
        match self.get(key) {
            None => Ok(None),
            Some(item) => match &item.val {
                Val::Array(a) => a
                    .iter()
                    .map(|e| self.num(key, e))
                    .collect::<Result<Vec<_>, _>>()
                    .map(Some),
                _ => Err(self.wrong(key, item, "an array of numbers")),
            },
        }
    }

    pub fn vec_f64(&self, key: &str) -> Result<Vec<f64>, ConfigError> {
        self.opt_vec_f64(key)?
            .ok_or_else(|| self.missing(key, "an array of numbers"))
    }

    pub fn opt_str(&self, key: &str) -> Result<Option<String>, ConfigError> {
        match self.get(key) {
            None => Ok(None),
            Some(item) => match &item.val {
                Val::Str(s) => Ok(Some(s.clone())),
                _ => Err(self.wrong(key, item, "a string")),
            },
        }
    }

    pub fn str(&self, key: &str) -> Result<String, ConfigError> {
        self.opt_str(key)?
            .ok_or_else(|| self.missing(key, "a string"))
    }

    pub fn opt_bool(&self, key: &str) -> Result<Option<bool>, ConfigError> {
        match self.get(key) {
            None => Ok(None),
            Some(item) => match item.val {
                Val::Bool(b) => Ok(Some(b)),
                _ => Err(self.wrong(key, item, "true or false")),
            },
        }
    }

    pub fn opt_table(&self, key: &str) -> Result<Option<Reader<'a>>, ConfigError> {
        self.get(key)
            .map(|i| Reader::new(&self.field(key), i))
            .transpose()
    }

    pub fn table(&self, key: &str) -> Result<Reader<'a>, ConfigError> {
        self.opt_table(key)?
            .ok_or_else(|| self.missing(key, "a table"))
    }

    /// An array of tables (`[[key]]`); absent means empty.
    pub fn tables(&self, key: &str) -> Result<Vec<Reader<'a>>, ConfigError> {
        match self.get(key) {
            None => Ok(Vec::new()),
            Some(item) => match &item.val {
                Val::Array(a) => a
                    .iter()
                    .enumerate()
                    .map(|(i, e)| Reader::new(&format!("{}[{i}]", self.field(key)), e))
                    .collect(),
                _ => Err(self.wrong(key, item, "an array of tables")),
            },
        }
    }

    /// Field `key` as JSON, whatever its shape (a table of parameters
    /// handed on to a program that reads them itself, as an external
    /// node's `params`); numbers as [`Reader::f64`] checks them.
    pub fn opt_json(&self, key: &str) -> Result<Option<serde_json::Value>, ConfigError> {
        fn conv(r: &Reader, key: &str, item: &Item) -> Result<serde_json::Value, ConfigError> {
            use serde_json::Value as J;
            Ok(match &item.val {
                Val::Str(s) => J::from(s.clone()),
                Val::Bool(b) => J::from(*b),
                Val::Int(i) => J::from(*i),
                Val::Float(_) => J::from(r.num(key, item)?),
                Val::Array(a) => J::Array(
                    a.iter()
                        .map(|x| conv(r, key, x))
                        .collect::<Result<_, _>>()?,
                ),
                Val::Table(t) => J::Object(
                    t.iter()
                        .map(|(k, x)| Ok((k.clone(), conv(r, key, x)?)))
                        .collect::<Result<_, ConfigError>>()?,
                ),
            })
        }
        self.get(key).map(|item| conv(self, key, item)).transpose()
    }

    /// A table of strings (`{ a = "x", b = "y" }`).
    pub fn string_map(&self, key: &str) -> Result<BTreeMap<String, String>, ConfigError> {
        let mut out = BTreeMap::new();
        if let Some(r) = self.opt_table(key)? {
            for k in r.keys() {
                out.insert(k.clone(), r.str(&k)?);
            }
        }
        Ok(out)
    }

    /// An array of arrays of numbers (`b = [[5, 5, 1], [4, 4, 0.8]]`), each
    /// row of length `cols`.
    pub fn opt_matrix(&self, key: &str, cols: usize) -> Result<Option<Vec<Vec<f64>>>, ConfigError> {
        let Some(item) = self.get(key) else {
            return Ok(None);
        };
        let Val::Array(rows) = &item.val else {
            return Err(self.wrong(key, item, "an array of arrays of numbers"));
        };
        let mut out = Vec::new();
        for (i, row) in rows.iter().enumerate() {
            let Val::Array(a) = &row.val else {
                return Err(self.wrong(&format!("{key}[{i}]"), row, "an array of numbers"));
            };
            let v = a
                .iter()
                .map(|e| self.num(key, e))
                .collect::<Result<Vec<f64>, _>>()?;
            if v.len() != cols {
                return Err(ConfigError {
                    origin: row.origin.clone(),
                    field: format!("{}[{i}]", self.field(key)),
                    message: format!(
                        "has {} entries, expected {cols} (one per coordinate)",
                        v.len()
                    ),
                });
            }
            out.push(v);
        }
        Ok(Some(out))
    }

    /// A vector of exactly `n` numbers.
    pub fn vec_len(&self, key: &str, n: usize) -> Result<Vec<f64>, ConfigError> {
        let v = self.vec_f64(key)?;
        if v.len() != n {
            return Err(self.error(
                key,
                format!("has {} entries, expected {n} (one per coordinate)", v.len()),
            ));
        }
        Ok(v)
    }

    /// Refuse a vector with an entry <= 0, saying `why` it must be positive.
    /// A required finite number > 0.
    pub fn positive(&self, key: &str) -> Result<f64, ConfigError> {
        let v = self.f64(key)?;
        if !(v.is_finite() && v > 0.0) {
            return Err(self.error(key, format!("{v}: expected a positive number")));
        }
        Ok(v)
    }

    /// An optional finite number >= 0.
    pub fn opt_non_negative(&self, key: &str) -> Result<Option<f64>, ConfigError> {
        match self.opt_f64(key)? {
            Some(v) if !(v.is_finite() && v >= 0.0) => {
                Err(self.error(key, format!("{v}: expected a number >= 0")))
            }
            v => Ok(v),
        }
    }

    pub fn positive_entries(&self, key: &str, v: &[f64], why: &str) -> Result<(), ConfigError> {
        if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| **x <= 0.0) {
            return Err(self.error(key, format!("entry {i} = {x}: {why}")));
        }
        Ok(())
    }

    /// Refuse every key that no accessor asked for.
    pub fn finish(&self) -> Result<(), ConfigError> {
        let used = self.used.borrow();
        if let Some((k, item)) = self.table.iter().find(|(k, _)| !used.contains(*k)) {
            let known: Vec<&str> = used.iter().map(String::as_str).collect();
            return Err(ConfigError {
                origin: item.origin.clone(),
                field: self.field(k),
                message: format!("unknown field (known here: {})", known.join(", ")),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SRC: &str = "[a]\nx = 1.5\ny = [1, 2.5]\nname = \"hi\"\n\n[a.b]\nflag = true\n";

    #[test]
    fn reads_with_locations() {
        let root = parse_toml("g.toml", SRC).unwrap();
        let r = Reader::new("", &root).unwrap();
        let a = r.table("a").unwrap();
        assert_eq!(a.f64("x").unwrap(), 1.5);
        assert_eq!(a.vec_f64("y").unwrap(), vec![1.0, 2.5]);
        let e = a.str("x").unwrap_err();
        assert_eq!(
            e.to_string(),
            "g.toml:2:5: field `a.x`: expected a string, found a float"
        );
        let e = a.f64("missing").unwrap_err();
        assert!(e.to_string().contains("field `a.missing`: missing"));
    }

    #[test]
    fn unknown_fields_are_refused_with_line() {
        let root = parse_toml("g.toml", SRC).unwrap();
        let r = Reader::new("", &root).unwrap();
        let a = r.table("a").unwrap();
        a.f64("x").unwrap();
        a.vec_f64("y").unwrap();
        a.table("b").unwrap();
        let e = a.finish().unwrap_err();
        assert_eq!(e.field, "a.name");
        assert!(e.to_string().starts_with("g.toml:4:8:"), "{e}");
    }

    #[test]
    fn syntax_error_has_line() {
        let e = parse_toml("bad.toml", "[a]\nx = = 3\n").unwrap_err();
        assert!(e.to_string().starts_with("bad.toml:2:"), "{e}");
    }

    #[test]
    fn overrides_replace_and_create() {
        let mut root = parse_toml("g.toml", SRC).unwrap();
        apply_override(&mut root, "a.x=0.25").unwrap();
        apply_override(&mut root, "a.b.flag=false").unwrap();
        apply_override(&mut root, "a.model=helicopter4").unwrap();
        apply_override(&mut root, "c.d=[1,2]").unwrap();
        let r = Reader::new("", &root).unwrap();
        let a = r.table("a").unwrap();
        assert_eq!(a.f64("x").unwrap(), 0.25);
        assert_eq!(a.str("model").unwrap(), "helicopter4");
        assert_eq!(a.table("b").unwrap().opt_bool("flag").unwrap(), Some(false));
        let e = a.str("x").unwrap_err();
        assert!(e.to_string().starts_with("--set a.x=0.25"), "{e}");
        apply_override(&mut root, "a.y.1=7").unwrap();
        let r = Reader::new("", &root).unwrap();
        assert_eq!(r.table("a").unwrap().vec_f64("y").unwrap(), vec![1.0, 7.0]);
        assert!(apply_override(&mut root, "a.y.5=7")
            .unwrap_err()
            .to_string()
            .contains("no index 5"));
        assert!(apply_override(&mut root, "a.x.y=1").is_err());
        assert!(apply_override(&mut root, "nokey").is_err());
    }
}
