//! The figures a graph file declares (`[[figures]]`), drawn with plotters
//! as PNG and SVG. Text is set in DejaVu Sans (embedded, so no system font
//! is needed).

use lagnet::graph::FigureSpec;
use lagnet::metrics::Series;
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
}

fn lines<'a>(
    fig: &FigureSpec,
    load: &dyn Fn(&str) -> Result<Cow<'a, Series>, String>,
) -> Result<Vec<Line>, String> {
    let mut out = Vec::new();
    for s in &fig.series {
        let data = load(&s.key)?;
        let y = data.col(&s.field).ok_or_else(|| {
            format!(
                "figure {}: topic {} has no field {} (fields: {})",
                fig.file,
                s.key,
                s.field,
                data.columns.join(", ")
            )
        })?;
        let xname = s.x_field.as_deref().unwrap_or("t");
        let x = data
            .col(xname)
            .ok_or_else(|| format!("figure {}: topic {} has no field {xname}", fig.file, s.key))?;
        let points = data
            .rows
            .iter()
            .map(|r| (r[x], r[y]))
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .collect();
        out.push(Line {
            label: s.label.clone(),
            dashed: s.dashed,
            points,
        });
    }
    Ok(out)
}

fn bounds(lines: &[Line]) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (x, y) in lines.iter().flat_map(|l| l.points.iter()) {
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

fn render<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    fig: &FigureSpec,
    title: &str,
    lines: &[Line],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| format!("figure {}: {x:?}", fig.file);
    root.fill(&WHITE).map_err(e)?;
    let ((x0, x1), (y0, y1)) = bounds(lines);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(18)
        .x_label_area_size(50)
        .y_label_area_size(70)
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
    for (i, l) in lines.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let style = color.stroke_width(2);
        let legend = move |(x, y): (i32, i32)| {
            PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2))
        };
        if l.dashed {
            chart
                .draw_series(DashedLineSeries::new(l.points.iter().copied(), 8, 5, style))
                .map_err(e)?
                .label(l.label.as_str())
                .legend(legend);
        } else {
            chart
                .draw_series(LineSeries::new(l.points.iter().copied(), style))
                .map_err(e)?
                .label(l.label.as_str())
                .legend(legend);
        }
    }
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(match fig.legend.as_str() {
            "upper-left" => SeriesLabelPosition::UpperLeft,
            "lower-right" => SeriesLabelPosition::LowerRight,
            "lower-left" => SeriesLabelPosition::LowerLeft,
            _ => SeriesLabelPosition::UpperRight,
        })
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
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
    let title = if subtitle.is_empty() {
        fig.title.clone()
    } else {
        format!("{} ({subtitle})", fig.title)
    };
    let png = out_dir.join(format!("{}.png", fig.file));
    let svg = out_dir.join(format!("{}.svg", fig.file));
    render(
        BitMapBackend::new(&png, (1100, 620)).into_drawing_area(),
        fig,
        &title,
        &lines,
    )?;
    render(
        SVGBackend::new(&svg, (1100, 620)).into_drawing_area(),
        fig,
        &title,
        &lines,
    )?;
    Ok(vec![png, svg])
}
