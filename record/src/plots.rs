//! The figures a graph file declares (`[[figures]]`), drawn with plotters
//! as PNG and SVG. Text is set in DejaVu Sans (embedded, so no system font
//! is needed).

use lagnet_graph::graph::{CircleSource, FigureSpec};
use lagnet_graph::metrics::Series;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Once;

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
    RGBColor(127, 127, 127),
];

fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // registering an embedded, valid TTF cannot fail
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

struct Line {
    label: String,
    dashed: bool,
    points: Vec<(f64, f64)>,
    /// Marks along the line: position and, for a triangle, the heading.
    marks: Vec<(f64, f64, Option<f64>)>,
}

/// A closed outline (vertices in order).
struct Outline {
    label: String,
    points: Vec<(f64, f64)>,
    dashed: bool,
}

/// Light grey of the outlines (the printed figures' grey trapezoid).
const OUTLINE: RGBColor = RGBColor(150, 150, 150);
/// Pixel size of a mark (triangle length, tip to base).
const MARK_PX: f64 = 12.0;

fn column(fig: &FigureSpec, data: &Series, key: &str, field: &str) -> Result<usize, String> {
    data.col(field).ok_or_else(|| {
        format!(
            "figure {}: topic {key} has no field {field} (fields: {})",
            fig.file,
            data.columns().join(", ")
        )
    })
}

/// Sample indices at the first sample at or after each multiple of `every`
/// seconds of `t` (from 0).
fn mark_rows(t: &[f64], every: f64) -> Vec<usize> {
    let mut out = Vec::new();
    let mut next = 0.0_f64;
    for (i, &ti) in t.iter().enumerate() {
        if ti.is_finite() && ti >= next - 1e-9 {
            out.push(i);
            // skip multiples a sparse series jumped over
            next = ((ti + 1e-9) / every).floor() * every + every;
        }
    }
    out
}

fn outlines<'a>(
    fig: &FigureSpec,
    load: &dyn Fn(&str) -> Result<Cow<'a, Series>, String>,
) -> Result<Vec<Outline>, String> {
    let mut out = Vec::new();
    for p in &fig.polygons {
        let data = load(&p.key)?;
        let xs =
            p.x.iter()
                .map(|f| column(fig, &data, &p.key, f))
                .collect::<Result<Vec<_>, _>>()?;
        let ys =
            p.y.iter()
                .map(|f| column(fig, &data, &p.key, f))
                .collect::<Result<Vec<_>, _>>()?;
        let t = column(fig, &data, &p.key, "t")?;
        let row = sample_at(&data, t, p.at).ok_or_else(|| {
            format!(
                "figure {}: topic {} has no sample {}",
                fig.file,
                p.key,
                p.at.map_or("at all".to_string(), |a| format!("near t = {a} s"))
            )
        })?;
        let points: Vec<(f64, f64)> = xs
            .iter()
            .zip(&ys)
            .map(|(&x, &y)| (row[x], row[y]))
            .collect();
        if points
            .iter()
            .any(|(x, y)| !(x.is_finite() && y.is_finite()))
        {
            return Err(format!(
                "figure {}: polygon of {} has a non-finite vertex",
                fig.file, p.key
            ));
        }
        out.push(Outline {
            label: p.label.clone(),
            points,
            dashed: false,
        });
    }
    for c in &fig.circles {
        let (cx, cy, rad) = match &c.source {
            CircleSource::Fixed { x, y, radius } => (*x, *y, *radius),
            CircleSource::Recorded {
                key,
                x,
                y,
                radius,
                at,
            } => {
                let data = load(key)?;
                let (x, y, r, t) = (
                    column(fig, &data, key, x)?,
                    column(fig, &data, key, y)?,
                    column(fig, &data, key, radius)?,
                    column(fig, &data, key, "t")?,
                );
                let row = sample_at(&data, t, *at).ok_or_else(|| {
                    format!(
                        "figure {}: topic {key} has no sample for a circle",
                        fig.file
                    )
                })?;
                let (cx, cy, rad) = (row[x], row[y], row[r]);
                if !(cx.is_finite() && cy.is_finite() && rad.is_finite() && rad >= 0.0) {
                    return Err(format!(
                        "figure {}: circle of {key} is not finite",
                        fig.file
                    ));
                }
                (cx, cy, rad)
            }
        };
        let points = (0..=96)
            .map(|k| {
                let a = k as f64 / 96.0 * std::f64::consts::TAU;
                (cx + rad * a.cos(), cy + rad * a.sin())
            })
            .collect();
        out.push(Outline {
            label: c.label.clone(),
            points,
            dashed: c.dashed,
        });
    }
    Ok(out)
}

/// The sample nearest to `at` (the last one if `at` is None).
fn sample_at(data: &Series, t: usize, at: Option<f64>) -> Option<&[f64]> {
    match at {
        None => data.last_row(),
        Some(at) => data
            .rows()
            .filter(|r| r[t].is_finite())
            .min_by(|a, b| (a[t] - at).abs().total_cmp(&(b[t] - at).abs())),
    }
}

fn lines<'a>(
    fig: &FigureSpec,
    load: &dyn Fn(&str) -> Result<Cow<'a, Series>, String>,
) -> Result<Vec<Line>, String> {
    let mut out = Vec::new();
    for s in &fig.series {
        let data = load(&s.key)?;
        let y = column(fig, &data, &s.key, &s.field)?;
        let x = column(fig, &data, &s.key, s.x_field.as_deref().unwrap_or("t"))?;
        let tc = column(fig, &data, &s.key, "t")?;
        let in_range = |r: &&[f64]| {
            fig.t_range
                .is_none_or(|(a, b)| r[tc] >= a - 1e-9 && r[tc] <= b + 1e-9)
        };
        let rows: Vec<&[f64]> = data.rows().filter(in_range).collect();
        let points = rows
            .iter()
            .map(|r| (r[x], r[y] + s.offset))
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .collect();
        let mut marks = Vec::new();
        if let Some(every) = s.marks_every {
            let t = column(fig, &data, &s.key, "t")?;
            let h = match &s.heading {
                Some(f) => Some(column(fig, &data, &s.key, f)?),
                None => None,
            };
            let times: Vec<f64> = rows.iter().map(|r| r[t]).collect();
            for i in mark_rows(&times, every) {
                let r = rows[i];
                if r[x].is_finite() && r[y].is_finite() {
                    marks.push((
                        r[x],
                        r[y] + s.offset,
                        h.map(|h| r[h]).filter(|a| a.is_finite()),
                    ));
                }
            }
        }
        out.push(Line {
            label: s.label.clone(),
            dashed: s.dashed,
            points,
            marks,
        });
    }
    Ok(out)
}

fn bounds(lines: &[Line], outlines: &[Outline]) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    let all = lines
        .iter()
        .flat_map(|l| l.points.iter())
        .chain(outlines.iter().flat_map(|o| o.points.iter()));
    for (x, y) in all {
        x0 = x0.min(*x);
        x1 = x1.max(*x);
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    if !x0.is_finite() {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let pad = |a: f64, b: f64| {
        let d = if b > a {
            (b - a) * 0.05
        } else {
            a.abs().max(1.0) * 0.05
        };
        (a - d, b + d)
    };
    (if x1 > x0 { (x0, x1) } else { pad(x0, x1) }, pad(y0, y1))
}

/// The canvas: 1100 x 620 pixels; a figure with equal axes is narrowed
/// (down to 780 px or the title's width) towards its data's aspect ratio, so
/// the plane is not mostly empty margin.
fn canvas(fig: &FigureSpec, title: &str, lines: &[Line], outlines: &[Outline]) -> (u32, u32) {
    const W: u32 = 1100;
    const H: u32 = 620;
    if !fig.equal_axes {
        return (W, H);
    }
    let ((x0, x1), (y0, y1)) = bounds(lines, outlines);
    // the plotting area's height, as `render` lays it out (title ~ 40 px)
    let ph = (H - 40 - 2 * 18 - 50) as f64;
    let want = ph * (x1 - x0) / (y1 - y0) + (2 * 18 + 70) as f64;
    let title_w = ("sans-serif", 22)
        .into_font()
        .box_size(title)
        .map_or(W, |(w, _)| w + 40);
    // a title wider than the canvas keeps the full width (and is clipped)
    let least = 780.0_f64.max(title_w as f64).min(W as f64);
    (want.clamp(least, W as f64) as u32, H)
}

/// Widen one of the ranges so a unit on x spans as many pixels as a unit
/// on y in a plotting area of `w` x `h` pixels.
fn equalize(
    ((x0, x1), (y0, y1)): ((f64, f64), (f64, f64)),
    w: f64,
    h: f64,
) -> ((f64, f64), (f64, f64)) {
    let (sx, sy) = ((x1 - x0) / w, (y1 - y0) / h); // units per pixel
    if sx > sy {
        let (c, half) = ((y0 + y1) / 2.0, sx * h / 2.0);
        ((x0, x1), (c - half, c + half))
    } else {
        let (c, half) = ((x0 + x1) / 2.0, sy * w / 2.0);
        ((c - half, c + half), (y0, y1))
    }
}

/// The points of a polyline worth drawing at `sx`, `sy` pixels per unit:
/// a point within half a pixel of the last one kept is dropped (the first
/// and last are always kept), so the drawn line is within half a pixel of
/// the full one. A 120 s run at 200 Hz has 24 000 samples per line on ~1000
/// pixels of width; drawing and storing all of them was most of a
/// figure's cost and size.
fn thin(points: &[(f64, f64)], sx: f64, sy: f64) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(points.len().min(8192));
    for (i, &(x, y)) in points.iter().enumerate() {
        let keep = match out.last() {
            None => true,
            Some(&(lx, ly)) => i + 1 == points.len() || ((x - lx) * sx).hypot((y - ly) * sy) >= 0.5,
        };
        if keep {
            out.push((x, y));
        }
    }
    out
}

/// A triangle of [`MARK_PX`] pointing along `heading` (rad, from +x, in
/// data space), as pixel offsets from its centre; `sx`, `sy` are pixels
/// per unit, so the drawn direction is right on unequal axes too.
fn triangle(heading: f64, sx: f64, sy: f64) -> Vec<(i32, i32)> {
    let (dx, dy) = (heading.cos() * sx, -heading.sin() * sy); // screen y grows down
    let n = dx.hypot(dy).max(1e-12);
    let (ux, uy) = (dx / n, dy / n);
    let (px, py) = (-uy, ux);
    let (l, w) = (MARK_PX, MARK_PX * 0.28); // slim: the tip must read at a glance
    let at = |a: f64, b: f64| {
        (
            (ux * a + px * b).round() as i32,
            (uy * a + py * b).round() as i32,
        )
    };
    vec![at(l * 2.0 / 3.0, 0.0), at(-l / 3.0, w), at(-l / 3.0, -w)]
}

fn render<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    fig: &FigureSpec,
    title: &str,
    lines: &[Line],
    outlines: &[Outline],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| format!("figure {}: {x:?}", fig.file);
    root.fill(&WHITE).map_err(e)?;
    let area = root.titled(title, ("sans-serif", 22)).map_err(e)?;
    const MARGIN: u32 = 18;
    const X_LABELS: u32 = 50;
    const Y_LABELS: u32 = 70;
    let (w, h) = area.dim_in_pixel();
    let (pw, ph) = (
        w.saturating_sub(2 * MARGIN + Y_LABELS).max(1) as f64,
        h.saturating_sub(2 * MARGIN + X_LABELS).max(1) as f64,
    );
    let mut b = bounds(lines, outlines);
    if fig.equal_axes {
        b = equalize(b, pw, ph);
    }
    let ((x0, x1), (y0, y1)) = b;
    let (sx, sy) = (pw / (x1 - x0), ph / (y1 - y0));
    let mut chart = ChartBuilder::on(&area)
        .margin(MARGIN)
        .x_label_area_size(X_LABELS)
        .y_label_area_size(Y_LABELS)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc(fig.x_label.as_str())
        .y_desc(fig.y_label.as_str())
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 17))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(e)?;
    for o in outlines {
        let mut closed = o.points.clone();
        closed.push(o.points[0]);
        let series = if o.dashed {
            chart
                .draw_series(DashedLineSeries::new(closed, 6, 4, OUTLINE.stroke_width(2)))
                .map_err(e)?
        } else {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    closed,
                    OUTLINE.stroke_width(3),
                )))
                .map_err(e)?
        };
        if !o.label.is_empty() {
            series.label(o.label.as_str()).legend(|(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], OUTLINE.stroke_width(3))
            });
        }
    }
    for (i, l) in lines.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let style = color.stroke_width(2);
        let legend = move |(x, y): (i32, i32)| {
            PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2))
        };
        let points = thin(&l.points, sx, sy);
        if l.dashed {
            chart
                .draw_series(DashedLineSeries::new(points, 8, 5, style))
                .map_err(e)?
                .label(l.label.as_str())
                .legend(legend);
        } else {
            chart
                .draw_series(LineSeries::new(points, style))
                .map_err(e)?
                .label(l.label.as_str())
                .legend(legend);
        }
        let marks = l.marks.iter().map(|&(x, y, h)| match h {
            Some(h) => EmptyElement::at((x, y)) + Polygon::new(triangle(h, sx, sy), color.filled()),
            None => {
                EmptyElement::at((x, y))
                    + Polygon::new(vec![(-3, -3), (3, -3), (3, 3), (-3, 3)], color.filled())
            }
        });
        chart.draw_series(marks).map_err(e)?;
    }
    let at = match fig.legend.as_str() {
        "upper-left" => SeriesLabelPosition::UpperLeft,
        "lower-right" => SeriesLabelPosition::LowerRight,
        "lower-left" => SeriesLabelPosition::LowerLeft,
        _ => SeriesLabelPosition::UpperRight,
    };
    legend(&mut chart, at).map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// Every figure's legend: the series' labels in a framed, lightly opaque box.
fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    at: SeriesLabelPosition,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(at)
        .draw()
}

/// Draw `fig` into `out_dir` as `<file>.png` and `<file>.svg`. `load` gives
/// the recorded series of a run-relative key; `subtitle` (the delays) is
/// appended to the title.
pub fn draw<'a>(
    fig: &FigureSpec,
    load: &dyn Fn(&str) -> Result<Cow<'a, Series>, String>,
    subtitle: &str,
    out_dir: &Path,
) -> Result<Vec<PathBuf>, String> {
    fonts();
    std::fs::create_dir_all(out_dir).map_err(|e| format!("{}: {e}", out_dir.display()))?;
    let lines = lines(fig, load)?;
    let outlines = outlines(fig, load)?;
    let title = if subtitle.is_empty() {
        fig.title.clone()
    } else {
        format!("{} ({subtitle})", fig.title)
    };
    let size = canvas(fig, &title, &lines, &outlines);
    let png = out_dir.join(format!("{}.png", fig.file));
    let svg = out_dir.join(format!("{}.svg", fig.file));
    render(
        BitMapBackend::new(&png, size).into_drawing_area(),
        fig,
        &title,
        &lines,
        &outlines,
    )?;
    render(
        SVGBackend::new(&svg, size).into_drawing_area(),
        fig,
        &title,
        &lines,
        &outlines,
    )?;
    Ok(vec![png, svg])
}

/// One line of a sweep figure: (x, mean, min, max) of a metric over the
/// seeds of each point.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepLine {
    pub label: String,
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// A reference line across a sweep figure (`lagnet sweep --mark`): a
/// bound, a limit, a printed value.
#[derive(Debug, Clone, PartialEq)]
pub struct Mark {
    /// Vertical (at x = `at`) or horizontal (at y = `at`).
    pub vertical: bool,
    pub at: f64,
    pub label: String,
}

impl Mark {
    /// `x=VALUE[:LABEL]` or `y=VALUE[:LABEL]`.
    pub fn parse(s: &str) -> Result<Mark, String> {
        let bad = || format!("--mark {s}: expected x=VALUE[:LABEL] or y=VALUE[:LABEL]");
        let (axis, rest) = s.split_once('=').ok_or_else(bad)?;
        let vertical = match axis.trim() {
            "x" => true,
            "y" => false,
            _ => return Err(bad()),
        };
        let (value, label) = rest.split_once(':').unwrap_or((rest, ""));
        let at: f64 = value.trim().parse().map_err(|_| bad())?;
        if !at.is_finite() {
            return Err(bad());
        }
        Ok(Mark {
            vertical,
            at,
            label: if label.is_empty() {
                format!("{axis} = {at}")
            } else {
                label.to_string()
            },
        })
    }
}

/// A category's name as an axis label: at most `max` characters.
fn short_label(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        s.to_string()
    } else {
        s.chars()
            .take(max - 1)
            .chain(std::iter::once('…'))
            .collect()
    }
}

/// Where group `j` of `n` sits within its category (a dodge), and the
/// width of its box, in category units.
fn dodge(j: usize, n: usize) -> (f64, f64) {
    let w = 0.8 / n.max(1) as f64;
    (-0.4 + (j as f64 + 0.5) * w, w * 0.8)
}

/// A sweep figure over categories: for each category (x = its index) and
/// each group, a box over the seeds' min-max with the mean as a bar
/// across it and a dot, the groups side by side within a category.
fn render_categories<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    lines: &[SweepLine],
    categories: &[String],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| format!("sweep figure: {x:?}");
    root.fill(&WHITE).map_err(e)?;
    let (_, (y0, y1)) = spread_bounds(lines);
    let k = categories.len().max(1);
    let area = root.titled(title, ("sans-serif", 20)).map_err(e)?;
    // the width a category has on a 1000-pixel figure, at ~7 px a character
    let max = (135 / k).clamp(10, 60);
    let names: Vec<String> = categories.iter().map(|c| short_label(c, max)).collect();
    // room above the boxes for the legend
    let y1 = y1 + (y1 - y0) * 0.25;
    let mut chart = ChartBuilder::on(&area)
        .margin(18)
        .x_label_area_size(60)
        .y_label_area_size(80)
        .build_cartesian_2d(-0.5..(k as f64 - 0.5), y0..y1)
        .map_err(e)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(4 * k + 1)
        .x_label_formatter(&|x: &f64| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < names.len() {
                names[i as usize].clone()
            } else {
                String::new()
            }
        })
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 17))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(e)?;
    for (j, l) in lines.iter().enumerate() {
        let color = PALETTE[j % PALETTE.len()];
        let (off, w) = dodge(j, lines.len());
        let boxes = l.points.iter().map(|&(x, _, lo, hi)| {
            Rectangle::new(
                [(x + off - w / 2.0, lo), (x + off + w / 2.0, hi)],
                color.mix(0.25).filled(),
            )
        });
        chart.draw_series(boxes).map_err(e)?;
        let outline = l.points.iter().map(|&(x, _, lo, hi)| {
            Rectangle::new(
                [(x + off - w / 2.0, lo), (x + off + w / 2.0, hi)],
                color.stroke_width(1),
            )
        });
        chart.draw_series(outline).map_err(e)?;
        let means = l.points.iter().map(|&(x, m, _, _)| {
            PathElement::new(
                vec![(x + off - w / 2.0, m), (x + off + w / 2.0, m)],
                color.stroke_width(3),
            )
        });
        chart
            .draw_series(means)
            .map_err(e)?
            .label(l.label.as_str())
            .legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 22, y + 5)], color.mix(0.5).filled())
            });
        chart
            .draw_series(
                l.points
                    .iter()
                    .map(|&(x, m, _, _)| Circle::new((x + off, m), 3, color.filled())),
            )
            .map_err(e)?;
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight).map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// The axes' bounds of a sweep figure: every point's min-max spread over
/// the seeds (x the varied value, or a category's index), as [`bounds`]
/// pads them.
fn spread_bounds(lines: &[SweepLine]) -> ((f64, f64), (f64, f64)) {
    let spread = Line {
        label: String::new(),
        dashed: false,
        points: lines
            .iter()
            .flat_map(|l| l.points.iter())
            .flat_map(|&(x, _, lo, hi)| [(x, lo), (x, hi)])
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect(),
        marks: Vec::new(),
    };
    bounds(&[spread], &[])
}

fn render_sweep<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    lines: &[SweepLine],
    marks: &[Mark],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| format!("sweep figure: {x:?}");
    root.fill(&WHITE).map_err(e)?;
    let ((mut x0, mut x1), (mut y0, mut y1)) = spread_bounds(lines);
    // the marks inside the axes, with a margin
    for m in marks {
        let (lo, hi) = if m.vertical {
            (&mut x0, &mut x1)
        } else {
            (&mut y0, &mut y1)
        };
        let pad = 0.05 * (*hi - *lo).abs().max(m.at.abs() * 0.1).max(1e-9);
        *lo = lo.min(m.at - pad);
        *hi = hi.max(m.at + pad);
    }
    let area = root.titled(title, ("sans-serif", 20)).map_err(e)?;
    let mut chart = ChartBuilder::on(&area)
        .margin(18)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 17))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(e)?;
    for (i, l) in lines.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        // the min-max band over seeds, then the mean with its points
        let mut band: Vec<(f64, f64)> = l.points.iter().map(|p| (p.0, p.3)).collect();
        band.extend(l.points.iter().rev().map(|p| (p.0, p.2)));
        if l.points.iter().any(|p| p.3 > p.2) {
            chart
                .draw_series(std::iter::once(Polygon::new(
                    band,
                    color.mix(0.18).filled(),
                )))
                .map_err(e)?;
        }
        chart
            .draw_series(LineSeries::new(
                l.points.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))
            .map_err(e)?
            .label(l.label.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2))
            });
        chart
            .draw_series(
                l.points
                    .iter()
                    .map(|p| Circle::new((p.0, p.1), 4, color.filled())),
            )
            .map_err(e)?;
    }
    for (i, m) in marks.iter().enumerate() {
        let color = RGBColor(90, 90, 90).mix(1.0 - 0.25 * (i % 3) as f64);
        let ends = if m.vertical {
            vec![(m.at, y0), (m.at, y1)]
        } else {
            vec![(x0, m.at), (x1, m.at)]
        };
        chart
            .draw_series(DashedLineSeries::new(ends, 8, 5, color.stroke_width(2)))
            .map_err(e)?
            .label(m.label.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2))
            });
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight).map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// One backend's sweep figure: boxes over `categories`, or lines.
fn render_either<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    lines: &[SweepLine],
    categories: Option<&[String]>,
    marks: &[Mark],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    match categories {
        Some(c) => render_categories(root, title, x_label, y_label, lines, c),
        None => render_sweep(root, title, x_label, y_label, lines, marks),
    }
}

/// Draw a sweep figure as `<base>.png` and `<base>.svg`: lines with bands
/// over a number axis, or, given `categories` (x = a category's index),
/// one box per category and group; `marks` are dashed reference lines
/// (over a number axis).
pub fn draw_sweep(
    title: &str,
    x_label: &str,
    y_label: &str,
    lines: &[SweepLine],
    categories: Option<&[String]>,
    marks: &[Mark],
    base: &Path,
) -> Result<Vec<PathBuf>, String> {
    fonts();
    if let Some(d) = base.parent() {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    let png = base.with_extension("png");
    let svg = base.with_extension("svg");
    let size = (1000, 620);
    render_either(
        BitMapBackend::new(&png, size).into_drawing_area(),
        title,
        x_label,
        y_label,
        lines,
        categories,
        marks,
    )?;
    render_either(
        SVGBackend::new(&svg, size).into_drawing_area(),
        title,
        x_label,
        y_label,
        lines,
        categories,
        marks,
    )?;
    Ok(vec![png, svg])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--mark`: parsed from `x=VALUE[:LABEL]` / `y=...`, refused
    /// otherwise; drawn as a labelled line, and the axes reach it.
    #[test]
    fn a_mark_is_drawn_where_it_says() {
        let m = Mark::parse("x=2:crowd bound").unwrap();
        assert_eq!(
            (m.vertical, m.at, m.label.as_str()),
            (true, 2.0, "crowd bound")
        );
        assert_eq!(Mark::parse("y=1.5").unwrap().label, "y = 1.5");
        for bad in ["z=1", "x=", "x=abc:l", "1.0", "x=inf"] {
            assert!(Mark::parse(bad).is_err(), "{bad}");
        }
        let dir = std::env::temp_dir().join(format!("lagnet-mark-{}", std::process::id()));
        let lines = vec![SweepLine {
            label: "min".into(),
            points: vec![(4.0, 2.0, 2.0, 2.0), (8.0, 1.0, 1.0, 1.0)],
        }];
        let marks = [m, Mark::parse("y=0.5:radius").unwrap()];
        let files = draw_sweep("t", "n", "d", &lines, None, &marks, &dir.join("f")).unwrap();
        let svg = std::fs::read_to_string(&files[1]).unwrap();
        assert!(
            svg.contains("crowd bound") && svg.contains("radius"),
            "labels"
        );
        // x = 2 and y = 0.5 lie outside the data (4..8, 1..2): the axes
        // grew to show them, so the tick labels include values below them
        let flat = svg.split_whitespace().collect::<Vec<_>>().join(" ");
        // (y stays within 0.5..2: a tick at 3.0 is the x axis', below the data's 4)
        assert!(flat.contains("> 3.0 </text>"), "the x axis reaches 2");
        assert!(flat.contains("> 0.6 </text>"), "the y axis reaches below 1");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A path figure whose title (with the delays appended) is wider than
    /// the canvas is drawn at the full width; it used to panic (a clamp
    /// whose lower end passed its upper).
    #[test]
    fn a_title_wider_than_the_canvas_keeps_the_full_width() {
        fonts();
        let fig = FigureSpec {
            file: "paths".into(),
            title: "t".into(),
            x_label: String::new(),
            y_label: String::new(),
            legend: "upper-right".into(),
            equal_axes: true,
            series: vec![],
            polygons: vec![],
            circles: vec![],
            t_range: None,
        };
        let title = "delays ".repeat(60);
        assert_eq!(canvas(&fig, &title, &[], &[]), (1100, 620));
        assert!(canvas(&fig, "short", &[], &[]).0 <= 1100);
    }

    #[test]
    fn marks_fall_on_the_first_sample_of_each_interval() {
        let t: Vec<f64> = (0..=250).map(|k| k as f64 * 0.005).collect(); // 200 Hz, 1.25 s
        let rows = mark_rows(&t, 0.5);
        let at: Vec<f64> = rows.iter().map(|&i| t[i]).collect();
        assert_eq!(at.len(), 3);
        for (a, want) in at.iter().zip([0.0, 0.5, 1.0]) {
            assert!((a - want).abs() < 1e-9, "{at:?}");
        }
        // a sparse series gets one mark per interval it has samples in
        let sparse = [0.0, 0.4, 1.3, 1.35, 2.6];
        let at: Vec<f64> = mark_rows(&sparse, 0.5).iter().map(|&i| sparse[i]).collect();
        assert_eq!(at, vec![0.0, 1.3, 2.6]);
    }

    /// Thinning keeps the ends, drops what lies within half a pixel of the
    /// last kept point, and keeps every point of a line that moves more.
    #[test]
    fn thinning_keeps_every_visible_point() {
        let dense: Vec<(f64, f64)> = (0..=1000).map(|i| (i as f64 * 1e-3, 0.0)).collect();
        let t = thin(&dense, 100.0, 100.0); // 0.1 px per sample
        assert_eq!(t.first(), dense.first());
        assert_eq!(t.last(), dense.last());
        assert!(t.len() <= 1000 / 5 + 2, "{}", t.len());
        for w in t.windows(2) {
            assert!((w[1].0 - w[0].0) * 100.0 <= 0.5 + 0.1 + 1e-9);
        }
        let zigzag: Vec<(f64, f64)> = (0..100).map(|i| (0.0, (i % 2) as f64)).collect();
        assert_eq!(thin(&zigzag, 1.0, 1.0), zigzag, "1 px jumps all kept");
    }

    #[test]
    fn a_triangle_points_along_its_heading() {
        // tip = the vertex farthest from the centre, in screen pixels (y down)
        let tip = |h: f64, sx: f64, sy: f64| {
            *triangle(h, sx, sy)
                .iter()
                .max_by_key(|(x, y)| x * x + y * y)
                .unwrap()
        };
        let (x, y) = tip(0.0, 10.0, 10.0);
        assert!(x > 0 && y == 0, "heading 0 points right: {x},{y}");
        let (x, y) = tip(std::f64::consts::FRAC_PI_2, 10.0, 10.0);
        assert!(x == 0 && y < 0, "heading pi/2 points up: {x},{y}");
        // 45 degrees on axes with twice as many pixels per unit on y: the
        // drawn direction is steeper than 45 degrees on screen
        let (x, y) = tip(std::f64::consts::FRAC_PI_4, 10.0, 20.0);
        assert!(x > 0 && -y > x, "{x},{y}");
    }

    #[test]
    fn equal_axes_give_a_unit_the_same_pixels_on_x_and_y() {
        let ((x0, x1), (y0, y1)) = equalize(((0.0, 6.0), (-2.0, 7.0)), 1000.0, 500.0);
        assert!((((x1 - x0) / 1000.0) - ((y1 - y0) / 500.0)).abs() < 1e-12);
        // the data stay inside
        assert!(x0 <= 0.0 && x1 >= 6.0 && y0 <= -2.0 && y1 >= 7.0);
    }
}
