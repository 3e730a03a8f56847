//! The figures a graph draws at the end of a run (`[[figures]]`): lines of
//! recorded fields, outlines and circles.

use serde::{Deserialize, Serialize};

/// One figure: lines of recorded fields against time (or another field).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FigureSpec {
    /// File stem in the run's `plots/` directory.
    pub file: String,
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Where the legend goes: upper-right (default), upper-left, lower-right, lower-left.
    pub legend: String,
    /// One metre on x is as long as one on y (`aspect = "equal"`), for
    /// paths in the plane.
    pub equal_axes: bool,
    pub series: Vec<SeriesSpec>,
    /// Closed outlines drawn under the lines (`[[figures.polygons]]`).
    pub polygons: Vec<PolygonSpec>,
    /// Circles around a recorded point (`[[figures.circles]]`).
    pub circles: Vec<CircleSpec>,
    /// Only the samples with t in [from, to] (`t_range = [from, to]`), as
    /// the printed figures split a run into intervals.
    pub t_range: Option<(f64, f64)>,
}

/// A circle of recorded radius around a recorded point, both fields of
/// one sample of one topic (nearest to `at`; default the last): e.g. an
/// agent's avoidance and conflict radii from its monitor (Fig. 7.4). With
/// no `key`, `x`, `y` and `radius` are numbers: a fixed circle (an
/// obstacle of Figs 6.8-6.10).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CircleSpec {
    pub source: CircleSource,
    pub label: String,
    pub dashed: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum CircleSource {
    Recorded {
        key: String,
        x: String,
        y: String,
        radius: String,
        at: Option<f64>,
    },
    Fixed {
        x: f64,
        y: f64,
        radius: f64,
    },
}

/// A closed outline whose vertices are recorded fields of one topic at one
/// instant: vertex j is (`x[j]`, `y[j]`) of the sample nearest to `at`
/// (default: the last sample of the run). E.g. the
/// desired formation, from the formation evaluator's `desired_x[i]`,
/// `desired_y[i]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolygonSpec {
    pub key: String,
    pub x: Vec<String>,
    pub y: Vec<String>,
    /// Simulated time of the sample (the nearest is taken); `None`: the last.
    pub at: Option<f64>,
    pub label: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeriesSpec {
    /// Run-relative key of the topic.
    pub key: String,
    /// Column of the topic's CSV, e.g. `q[0]`.
    pub field: String,
    /// x column (default `t`).
    pub x_field: Option<String>,
    pub label: String,
    pub dashed: bool,
    /// Marks along the line every this many simulated seconds (the first
    /// sample at or after each multiple, from t = 0).
    pub marks_every: Option<f64>,
    /// With marks: a field holding an angle (rad, from the +x axis); each
    /// mark is then a triangle pointing that way (a vehicle's heading).
    pub heading: Option<String>,
    /// Added to every y value (`offset = 2.0`): lines that would lie on
    /// each other drawn one above the other, as a schedule plot stacks its
    /// stations.
    #[serde(default)]
    pub offset: f64,
}
