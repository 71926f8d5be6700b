//! Training curves of a run as SVG line charts (plotters' SVG backend: text stays text, no
//! font files are needed), from the records of `RUN/metrics.jsonl`.

use anyhow::{Result, anyhow};
use iron_neural::logging::MetricsRecord;
use plotters::prelude::*;

/// One named line of a chart: (x, y) points in drawing order.
pub struct Series {
    /// The legend entry.
    pub name: String,
    /// (x, y) points.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// `value(record)` against the iteration, over the records of `stage`; non-finite values
    /// (and, on a log axis, non-positive ones) are left out.
    pub fn of_stage(
        name: &str,
        records: &[MetricsRecord],
        stage: u32,
        value: impl Fn(&MetricsRecord) -> Option<f64>,
    ) -> Self {
        let points = records
            .iter()
            .filter(|r| r.stage == stage)
            .filter_map(|r| value(r).map(|v| (r.iteration as f64, v)))
            .filter(|(_, v)| v.is_finite())
            .collect();
        Self {
            name: name.to_owned(),
            points,
        }
    }
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// A line chart of `series` as an SVG document (`None` when no series has a point).
/// `log_y` plots y on a log axis (points with y <= 0 are dropped there).
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    log_y: bool,
) -> Result<Option<String>> {
    // A log axis is drawn as a linear axis of log10(y), labelled with y.
    let kept: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|s| {
            s.points
                .iter()
                .filter(|&&(_, y)| !log_y || y > 0.0)
                .map(|&(x, y)| (x, if log_y { y.log10() } else { y }))
                .collect()
        })
        .collect();
    let all = || kept.iter().flatten();
    if all().next().is_none() {
        return Ok(None);
    }
    let (mut x0, mut x1, mut y0, mut y1) = all().fold(
        (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ),
        |(a, b, c, d), &(x, y)| (a.min(x), b.max(x), c.min(y), d.max(y)),
    );
    if x1 <= x0 {
        (x0, x1) = (x0 - 1.0, x1 + 1.0);
    }
    let pad = ((y1 - y0) * 0.05).max(1e-3);
    (y0, y1) = (y0 - pad, y1 + pad);
    let err = |e: &dyn std::fmt::Display| anyhow!("plotting `{title}`: {e}");
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (560, 300)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| err(&e))?;
        let y_format = |v: &f64| {
            if log_y {
                format!("{:.1e}", 10f64.powf(*v))
            } else {
                tick_label(*v, y1 - y0)
            }
        };
        let x_format = |v: &f64| tick_label(*v, x1 - x0);
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .y_label_formatter(&y_format)
            .x_label_formatter(&x_format)
            .draw()
            .map_err(|e| err(&e))?;
        for (i, pts) in kept.iter().enumerate() {
            let c = COLORS[i % COLORS.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(|e| err(&e))?
                .label(series[i].name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
            // Sparse series (validation every N iterations) also get a marker per point, so a
            // single point shows.
            if pts.len() < 20 {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                    .map_err(|e| err(&e))?;
            }
        }
        chart
            .configure_series_labels()
            .position(if log_y {
                SeriesLabelPosition::UpperRight
            } else {
                SeriesLabelPosition::LowerRight
            })
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    Ok(Some(svg))
}

/// A tick label with as many decimals as an axis spanning `range` needs (about 3 digits).
fn tick_label(v: f64, range: f64) -> String {
    let digits = (2.0 - range.abs().max(1e-12).log10().floor()).clamp(0.0, 6.0) as usize;
    format!("{v:.digits$}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_have_the_decimals_their_axis_needs() {
        assert_eq!(tick_label(1500.0, 2000.0), "1500");
        assert_eq!(tick_label(25.5, 5.0), "25.50");
        assert_eq!(tick_label(24.0, 6.0), "24.00");
        assert_eq!(tick_label(0.1234, 0.05), "0.1234");
    }

    #[test]
    fn a_chart_draws_one_polyline_per_series_and_names_them() {
        let s = [
            Series {
                name: "stage 1".into(),
                points: (0..50)
                    .map(|i| (i as f64, 1.0 / (1.0 + i as f64)))
                    .collect(),
            },
            Series {
                name: "stage 2".into(),
                points: (0..20).map(|i| (i as f64, 0.5)).collect(),
            },
        ];
        let svg = line_chart("loss", "iteration", "L1", &s, true)
            .unwrap()
            .unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..80.min(svg.len())]);
        // Each series: its line (width 2, 50 or 20 points) and its legend mark, in its colour.
        for (c, points) in [("#1F77B4", 50), ("#FF7F0E", 20)] {
            let lines: Vec<&str> = svg
                .split("<polyline")
                .filter(|p| p.contains(&format!("stroke=\"{c}\"")))
                .collect();
            assert_eq!(lines.len(), 2, "{c}");
            let drawn = lines
                .iter()
                .find(|p| p.contains("stroke-width=\"2\""))
                .unwrap();
            let pts = drawn
                .split("points=\"")
                .nth(1)
                .unwrap()
                .split('"')
                .next()
                .unwrap();
            assert_eq!(pts.split_whitespace().count(), points, "{c}");
        }
        for text in ["loss", "iteration", "stage 1", "stage 2"] {
            assert!(svg.contains(text), "missing `{text}`");
        }
        let empty = [Series {
            name: "x".into(),
            points: vec![(1.0, -1.0)],
        }];
        assert!(line_chart("t", "x", "y", &empty, true).unwrap().is_none());
        assert!(line_chart("t", "x", "y", &empty, false).unwrap().is_some());
    }
}
